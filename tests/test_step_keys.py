"""Every step of the main job is keyed by exactly what its function reads: its conf, which it
receives as it is keyed, and no default hidden in the function's signature."""
import copy
import inspect

import pytest

from gcsa_hloc import steps
from gcsa_hloc.steps import Step, Steps
from pipelines import lamar_localize

ARGS = ["--reranker", "none", "gcsa", "--oracle", "--matcher", "mnn", "--train_conf", "tiny",
        "--num_label_candidates", "16", "--num_pairs_map", "5", "--num_loc", "1", "--no_pictures"]


@pytest.fixture(scope="module")
def calls(tiny_scene, tmp_path_factory):
    """Each Steps.run of one main-job run: (name, label, fn, conf, conf_as, keyword arguments
    the function received)."""
    seen = []
    original = Steps.run

    def recording(self, name, label, fn, conf, **options):
        def spy(**kwargs):
            seen.append((name, label, fn, copy.deepcopy(conf), options.get("conf_as", "conf"),
                         kwargs))
            return fn(**kwargs)
        return original(self, name, label, spy, conf, **options)

    out = tmp_path_factory.mktemp("step-keys")
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(Steps, "run", recording)
        lamar_localize.main(["--scene_dir", str(tiny_scene), "--outputs", str(out), *ARGS])
    return seen


def leaves(value, path=()):
    """(path, value) of every leaf of a nested conf (dicts and lists)."""
    if isinstance(value, dict):
        for k, v in value.items():
            yield from leaves(v, (*path, k))
    elif isinstance(value, list) and value:
        for i, v in enumerate(value):
            yield from leaves(v, (*path, i))
    else:
        yield path, value


def changed(conf, path, value):
    """A copy of conf with the leaf at `path` replaced by something else of its kind."""
    conf = copy.deepcopy(conf)
    *parents, last = path
    holder = conf
    for p in parents:
        holder = holder[p]
    old = holder[last]
    holder[last] = (not old if isinstance(old, bool) else old + 1 if isinstance(old, (int, float))
                    else [] if old is None else f"{old}-changed")
    return conf


def test_every_step_of_the_main_job_runs_through_one_call(calls):
    assert {name for name, *_ in calls} == set(steps.VERSIONS)


def test_a_step_function_reads_no_default(calls):
    """Every parameter of a step's function is passed (its conf, inputs, outputs, device) or
    is None by default (an option left out): a default value the function would read, such as
    a max_error in triangulate's signature, is not in the step's key."""
    for name, label, fn, conf, conf_as, kwargs in calls:
        unpassed = [p for p in inspect.signature(fn).parameters.values()
                    if p.name not in kwargs and p.kind not in (p.VAR_POSITIONAL, p.VAR_KEYWORD)]
        assert all(p.default is None for p in unpassed), (name, label, fn.__name__, unpassed)
        assert fn.__closure__ is None and "<" not in fn.__qualname__, fn  # nothing captured
        received = kwargs if conf_as is None else {conf_as: kwargs[conf_as]}
        expected = conf if conf_as is None else {conf_as: conf}
        assert {k: received[k] for k in expected} == expected, (name, label)


def test_a_step_key_follows_every_conf_value(calls, tmp_path, monkeypatch):
    """Changing any value of a step's conf, or its version, changes its key."""
    for name, label, _, conf, _, _ in calls:
        key = Step(tmp_path, name, label, conf, {}).key
        for path, value in leaves(conf):
            if path:
                assert Step(tmp_path, name, label, changed(conf, path, value), {}).key != key, (
                    name, path)
        monkeypatch.setitem(steps.VERSIONS, name, steps.VERSIONS[name] + 1)
        assert Step(tmp_path, name, label, conf, {}).key != key, name
        monkeypatch.undo()
