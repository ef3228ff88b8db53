"""What a pipeline step is: a conf plus the identities of its inputs, and its own output folder.

As LaMAR's tasks do, a step lives in a readable folder, `<root>/<step>/<label>-<key>/`, with a
`configuration.json` beside its files that says what made them. Unlike LaMAR, the key hashes the
identity of every input as well as the resolved conf: the identity of a file from outside (a
scene's images and metadata, a user's checkpoint) is the digest of its content, and that of
another step's output is that step's own identity. So a changed input recomputes exactly the
steps that depend on it, and a different scene in a folder of the same name shares nothing.
Content digests are cached by (size, mtime, inode), so an unchanged file is not read twice.
The key also holds the step's version (`VERSIONS`), so a change of algorithm that changes a
step's outputs, once its version is bumped, never reuses what the old code wrote.
"""
from __future__ import annotations

import hashlib
import json
from contextlib import nullcontext
from pathlib import Path
from typing import Any, Callable, ContextManager, Iterable, Mapping, Sequence

import torch

from . import logger
from .distributed import Dist, alone, barrier, broadcast
from .io import atomic_path, clean_temporaries

CONFIGURATION = "configuration.json"
# Bump a step's version when a change of its code changes what it writes.
VERSIONS = {"features": 1, "global": 1, "side_info": 1, "pairs": 1, "matches": 1, "sfm": 1,
            "labels": 1, "train": 1, "localization": 1}
IMAGE_SUFFIXES = {".jpg", ".jpeg", ".png"}
CHUNK = 1 << 20


def stable_hash(value: Any, length: int = 12) -> str:
    """Short hash of a JSON-able value, independent of dict order."""
    text = json.dumps(value, sort_keys=True, default=str)
    return hashlib.sha1(text.encode()).hexdigest()[:length]


class DigestCache:
    """Content digests (sha1) of files, remembered in a JSON file by path, size, mtime and
    inode; a file whose stat changed is read again. Concurrent writers may drop each other's
    entries, which only costs a re-read."""

    def __init__(self, path: Path | str | None):
        self.path = None if path is None else Path(path)
        self.entries: dict[str, list] = {}
        self.changed = False
        if self.path is not None and self.path.exists():
            try:
                self.entries = json.loads(self.path.read_text())
            except (OSError, ValueError):
                logger.warning("Ignoring the unreadable digest cache %s.", self.path)

    def digest(self, path: Path | str) -> str:
        """sha1 hex digest of the file's content."""
        path = Path(path).resolve()
        st = path.stat()
        stamp = [st.st_size, st.st_mtime_ns, st.st_ino]
        entry = self.entries.get(str(path))
        if entry is not None and entry[:3] == stamp:
            return entry[3]
        sha = hashlib.sha1()
        with open(path, "rb") as fd:
            while block := fd.read(CHUNK):
                sha.update(block)
        self.entries[str(path)] = [*stamp, sha.hexdigest()]
        self.changed = True
        return sha.hexdigest()

    def tree(self, root: Path | str, files: Iterable[Path]) -> str:
        """Identity of a set of files under `root`: their relative paths and contents."""
        root = Path(root)
        listing = sorted((f.relative_to(root).as_posix(), self.digest(f)) for f in files)
        return stable_hash(listing, 40)

    def save(self) -> None:
        if self.path is None or not self.changed:
            return
        with atomic_path(self.path) as tmp:
            tmp.write_text(json.dumps(self.entries))
        self.changed = False


def session_files(scene: Path, session_id: str) -> list[Path]:
    """The metadata files of a LaMAR session (everything but raw_data/): sensors, rigs,
    trajectories, records, radios, queries and proc/ alignments."""
    root = Path(scene) / "sessions" / session_id
    files = []
    for entry in root.iterdir():
        if entry.is_file():
            files.append(entry)
        elif entry.is_dir() and entry.name != "raw_data":
            files += [p for p in entry.rglob("*") if p.is_file()]
    return sorted(files)


def image_files(image_dir: Path) -> list[Path]:
    """Every image file below `image_dir`."""
    return sorted(p for p in Path(image_dir).rglob("*")
                  if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file())


class Step:
    """One step's output folder, named by its conf and the identities of its inputs."""

    def __init__(self, root: Path, name: str, label: str, conf: Any, inputs: dict[str, Any],
                 digests: DigestCache | None = None, folder: Path | None = None):
        self.name, self.label, self.conf, self.inputs = name, label, conf, inputs
        self.version = VERSIONS[name]
        self.key = stable_hash({"step": name, "version": self.version, "conf": conf,
                                "inputs": inputs})
        self.dir = Path(folder) if folder is not None else (
            Path(root) / name / f"{label}-{self.key}".replace("/", "-"))
        self.digests = digests if digests is not None else DigestCache(None)

    @property
    def identity(self) -> str:
        """What downstream steps record as this input."""
        return f"{self.name}/{self.dir.name}"

    def __truediv__(self, filename: str) -> Path:
        return self.dir / filename

    def configuration(self) -> dict:
        return {"step": self.name, "version": self.version, "label": self.label, "key": self.key,
                "conf": self.conf, "inputs": self.inputs}

    def outputs(self) -> list[Path]:
        """The files a finished step vouches for: all but hidden ones, its configuration and
        h5 files (those are appended by later runs, and their appenders check every item)."""
        return sorted(p for p in self.dir.rglob("*") if p.is_file() and p.name != CONFIGURATION
                      and p.suffix != ".h5" and not p.name.startswith("."))

    def _recorded(self) -> dict | None:
        """The configuration.json of a finished run of this very step, or None."""
        try:
            recorded = json.loads((self / CONFIGURATION).read_text())
        except (OSError, ValueError):
            return None
        same = {k: v for k, v in recorded.items() if k != "outputs"} == json.loads(
            json.dumps(self.configuration(), default=str))
        return recorded if same and isinstance(recorded.get("outputs"), dict) else None

    def _changed_outputs(self, recorded: dict) -> list[str]:
        """Recorded outputs that were removed or edited since."""
        changed = []
        for name, digest in recorded["outputs"].items():
            path = self.dir / name
            if not path.is_file() or self.digests.digest(path) != digest:
                changed.append(name)
        return changed

    @property
    def done(self) -> bool:
        """Whether the step finished before with this very conf and these inputs, and its
        outputs are still what it wrote (a file edited or emptied by hand redoes the step)."""
        recorded = self._recorded()
        if recorded is None:
            return False
        changed = self._changed_outputs(recorded)
        if changed:
            logger.warning("Outputs of %s changed since the step finished (%s): redoing it.",
                           self.dir, ", ".join(changed[:3]))
        return not changed

    def begin(self) -> Step:
        """Create the folder and remove what killed runs left in it."""
        self.dir.mkdir(parents=True, exist_ok=True)
        removed = clean_temporaries(self.dir)
        if removed:
            logger.info("Removed %d temporary file(s) of interrupted runs in %s.", removed, self.dir)
        return self

    def finish(self) -> Step:
        """Record the configuration and the digests of the outputs: the step is complete."""
        recorded = self._recorded()
        if recorded is not None and not self._changed_outputs(recorded):
            return self
        outputs = {p.relative_to(self.dir).as_posix(): self.digests.digest(p)
                   for p in self.outputs()}
        with atomic_path(self / CONFIGURATION) as tmp:
            tmp.write_text(json.dumps({**self.configuration(), "outputs": outputs}, indent=2,
                                      default=str) + "\n")
        self.digests.save()
        return self


class Steps:
    """The steps of one outputs root, with the digest cache of the files they read.

    Under torchrun (`dist`: this process's place in the group) every rank walks through the
    same steps: a sharded step runs on every rank, each computing its share; any other runs
    on rank 0 alone while the others wait; rank 0 alone decides whether a step is done and
    finishes it."""

    def __init__(self, root: Path | str,
                 timer: Callable[[str], ContextManager] = lambda what: nullcontext(),
                 dist: Dist | None = None):
        self.root = Path(root)
        self.digests = DigestCache(self.root / ".digests.json")
        self.timer = timer  # `with timer(what):` around the work of each step that runs
        self.dist = dist if dist is not None else Dist(0, 1, torch.device("cpu"))

    def step(self, name: str, label: str, conf: Any, **inputs: Any) -> Step:
        """The step `name` for this conf and these input identities (its folder is created)."""
        return self._step(name, label, conf, inputs, None)

    def at(self, folder: Path, name: str, conf: Any, **inputs: Any) -> Step:
        """The step `name` of a command whose user names its output folder (e.g. `python -m
        gcsa_hloc.train --output`): keyed as any step, but in `folder` whatever its key."""
        return self._step(name, Path(folder).name, conf, inputs, folder)

    def _step(self, name: str, label: str, conf: Any, inputs: dict[str, Any],
              folder: Path | None) -> Step:
        inputs = {k: (v.identity if isinstance(v, Step) else v) for k, v in inputs.items()}
        self.digests.save()  # the digests of this step's inputs survive a kill of the step
        return Step(self.root, name, label, conf, inputs, self.digests, folder).begin()

    def run(self, name: str, label: str, fn: Callable[..., Any], conf: Any, *, what: str,
            inputs: Mapping[str, Any], outputs: Mapping[str, str],
            given: Mapping[str, Any] | None = None, conf_as: str | None = "conf",
            step_as: str | None = None, append: bool = False, sharded: bool = False,
            also_writes: Sequence[Step] = ()) -> Step:
        """The step `name` keyed by its version, `conf` and `inputs` (identities or Steps), run
        unless it is done and finished: `fn(**given, **{arg: step / file of outputs},
        conf_as=conf)`, or `**conf` with `conf_as` None. So the function receives exactly the
        conf that keys it; `given` holds what the inputs already determine (their paths, the
        image names of a keyed session) and the device. `append`: the function always runs, as
        it adds only what is missing to its files; `also_writes`: steps whose files it adds to,
        finished with it; `step_as`: the argument that receives the Step itself (a training
        keys its checkpoints by it); `sharded`: under torchrun every rank runs the function,
        which shares the work among them (e.g. `distributed.h5_share`), where otherwise rank 0
        runs it alone while the others wait."""
        step = self.step(name, label, conf, **inputs)
        first = self.dist.rank == 0
        if broadcast(self.dist, (append or not step.done) if first else None):
            kwargs = {**(given or {}), **{arg: step / f for arg, f in outputs.items()},
                      **({step_as: step} if step_as else {})}
            with self.timer(what), (nullcontext() if sharded else alone()):
                if sharded or first:
                    fn(**kwargs, **(conf if conf_as is None else {conf_as: conf}))
        if first:
            for other in also_writes:
                other.finish()
            step.finish()
        barrier(self.dist)
        return step

    def file(self, path: Path | str | None) -> str | None:
        """Identity of an outside file (its content), None for None."""
        return None if path is None else self.digests.digest(path)

    def images(self, image_dir: Path) -> str:
        """Identity of every image below `image_dir`."""
        return self.digests.tree(image_dir, image_files(image_dir))

    def session(self, scene: Path, session_id: str) -> str:
        """Identity of a LaMAR session's metadata (poses, cameras, radios, queries)."""
        return self.digests.tree(Path(scene) / "sessions", session_files(scene, session_id))
