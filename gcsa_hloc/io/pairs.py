"""hloc's text lists: pairs files (`name0 name1` per line, ranked per query) and image lists."""
from __future__ import annotations

from pathlib import Path
from typing import Iterable, Sequence

from ..errors import FormatError
from .files import atomic_path, text_lines


def read_pairs(path: Path | str) -> list[tuple[str, str]]:
    """Pairs from an hloc pairs file; a malformed line raises FormatError naming file:line."""
    pairs = []
    for lineno, line in text_lines(path):
        tokens = line.split()
        if len(tokens) != 2:
            raise FormatError(
                f"{path}:{lineno}: expected two image names separated by a space, "
                f"got {len(tokens)} token(s): {line.rstrip()!r}"
            )
        pairs.append((tokens[0], tokens[1]))
    return pairs


def pairs_to_retrieval(pairs: Iterable[tuple[str, str]]) -> dict[str, list[str]]:
    """{query: [db, ...]} in file order (hloc's parse_retrieval)."""
    retrieval: dict[str, list[str]] = {}
    for q, r in pairs:
        retrieval.setdefault(q, []).append(r)
    return retrieval


def unique_pairs(pairs: Sequence[tuple[str, str]]) -> list[tuple[str, str]]:
    """Pairs with (a, b) / (b, a) duplicates removed, first orientation kept, in order."""
    seen, out = set(), []
    for a, b in pairs:
        key = (a, b) if a <= b else (b, a)
        if key not in seen:
            seen.add(key)
            out.append((a, b))
    return out


def write_pairs(path: Path | str, pairs: Iterable[tuple[str, str]]) -> None:
    """Write an hloc pairs file atomically, one `name0 name1` per line.

    Names are checked in one pass over the text (its tokens must be the names); only a bad
    file is searched pair by pair, to name the offending pair.
    """
    pairs = list(pairs)
    text = "".join([f"{a} {b}\n" for a, b in pairs])
    if text.split() != [name for pair in pairs for name in pair]:
        a, b = next((a, b) for a, b in pairs if f"{a} {b}".split() != [a, b])
        raise FormatError(
            f"Image names in pairs files must be non-empty strings without spaces: {a!r} {b!r}"
        )
    with atomic_path(path) as tmp:
        tmp.write_text(text)


def write_top_pairs(pairs: Path | str, ks: Iterable[int]) -> dict[int, Path]:
    """Beside a ranked pairs file, `<stem>-top<k>.txt` with the first k pairs of every query,
    for every k (the pairs that localization with the top k reads)."""
    pairs = Path(pairs)
    retrieval = pairs_to_retrieval(read_pairs(pairs))
    out = {}
    for k in sorted(set(ks)):
        out[k] = pairs.with_name(f"{pairs.stem}-top{k}.txt")
        write_pairs(out[k], [(q, r) for q, ranked in retrieval.items() for r in ranked[:k]])
    return out


def read_image_list(path: Path | str) -> list[str]:
    """First token of every line of an hloc image list; blank and `#` lines skipped."""
    names = []
    for _, line in text_lines(path):
        line = line.strip()
        if line and not line.startswith("#"):
            names.append(line.split()[0])
    return names
