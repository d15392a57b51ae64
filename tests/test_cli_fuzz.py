"""Property-based: generated and mangled command lines and config.json contents never end in a
traceback; bad input exits non-zero and changes nothing on disk."""

from __future__ import annotations

import contextlib
import io
import json
import shutil
import tempfile
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from iu.cli import main

pytestmark = pytest.mark.usefixtures("one_thread")

FLAGS = {
    "train": ["--experiment", "--tasks", "--task-list", "--intentional", "--seed", "--steps", "--out", "--eval-every",
              "--threads", "--scale", "--tau", "--batch-size", "--n-step", "--learner", "--twin-critics",
              "--precision", "--device", "--resume", "--full", "--schedule", "--epsilon"],
    "eval": ["--episodes", "--intentional-episodes", "--seed", "--json", "--scripted", "--experiment", "--task", "--action-repeat"],
    "video": ["--task", "--strip", "--out", "--seed", "--camera"],
    "tasks": ["--blocks", "--pad", "--kind"],
    "sweep": ["--experiment", "--seeds", "--tasks", "--schedule", "--steps", "--workers", "--out", "--ray",
              "--eval-every"],
    "plot": ["--out", "--run", "--max-step", "--no-scripted"],
}
VALUES = ["", " ", "-1", "0", "1", "3", "7", "200", "1e99", "nan", "abc", "near(red", "near(red, blue)",
          "gather_to_pad", "fig3-left", "fig9", "auto", "cuda", "true", "README.md", "/proc/x", "runs", "x;;y",
          "near(fist, red); near(fist,red)", "99999999999999999999", "--", "-"]


def _snapshot(root: Path) -> dict:
    return {str(p.relative_to(root)): p.read_bytes() if p.is_file() else None for p in sorted(root.rglob("*"))}


def _call(argv: list[str]) -> tuple[int, str]:
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        try:
            code = main(argv)
        except SystemExit as exc:  # argparse's own errors: usage and exit 2, no traceback
            code = exc.code if isinstance(exc.code, int) else 1
    return code, err.getvalue()


@pytest.fixture
def no_training(monkeypatch):
    """Valid command lines check their config as the real commands do, but train nothing."""
    import iu.experiments.sweep as sweep
    import iu.experiments.train as train_module
    import iu.experiments.video as video

    def fake_train(config, *, resume=False, progress=True):
        config = config.resolved()
        config.validate(200)
        config.stream()
        raise ValueError("(test) valid; not trained")

    def fake_sweep(config, *args, **kwargs):
        config.resolved().validate()
        raise ValueError("(test) valid; not swept")

    monkeypatch.setattr(train_module, "train", fake_train)
    monkeypatch.setattr(sweep, "run_sweep", fake_sweep)
    monkeypatch.setattr(video, "write_video", lambda run, task, out, **kw: out)
    monkeypatch.setattr(video, "write_strip", lambda run, task, out, **kw: out)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(command=st.sampled_from(sorted(FLAGS)), data=st.data())
def test_mangled_command_lines_never_end_in_a_traceback(command, data, tmp_path, monkeypatch, no_training):
    tokens = data.draw(st.lists(st.sampled_from(FLAGS[command]) | st.sampled_from(VALUES), max_size=6))
    if command in ("eval", "video", "plot") and data.draw(st.booleans()):
        tokens = [data.draw(st.sampled_from(["no/such/run", "README.md", "", "."])), *tokens]
    monkeypatch.chdir(tmp_path)
    (tmp_path / "README.md").write_text("a file, not a folder")
    before = _snapshot(tmp_path)
    code, err = _call([command, *tokens])
    assert "Traceback" not in err, err
    if code != 0:
        assert _snapshot(tmp_path) == before
        assert err.strip(), "a non-zero exit says why"


@pytest.fixture(scope="module")
def trained_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("fuzz") / "run"
    code = main(["train", "--tasks", "6", "--steps", "400", "--eval-every", "200", "--eval-episodes", "1",
                 "--eval-episodes-intentional", "1", "--warmup", "100", "--replay-size", "1000", "--out", str(out),
                 "--quiet", "--threads", "1"])
    assert code == 0
    return out


JSON = st.recursive(st.none() | st.booleans() | st.integers(-3, 10 ** 12) | st.floats(allow_nan=True)
                    | st.text(max_size=12), lambda inner: st.lists(inner, max_size=4)
                    | st.dictionaries(st.text(max_size=8), inner, max_size=4), max_leaves=8)


@st.composite
def mangled_configs(draw, original: dict) -> object:
    """A run's config.json with some fields dropped or replaced, or something else entirely."""
    if draw(st.integers(0, 4)) == 0:
        return draw(JSON)
    config = dict(original)
    for key in draw(st.lists(st.sampled_from(sorted(original)), max_size=3, unique=True)):
        if draw(st.booleans()):
            del config[key]
        else:
            config[key] = draw(JSON)
    return config


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_mangled_config_json_is_a_clear_error(data, trained_run, tmp_path, no_training):
    here = Path(tempfile.mkdtemp(dir=tmp_path))  # one folder per example
    run = here / "run"
    shutil.copytree(trained_run, run)
    original = json.loads((trained_run / "config.json").read_text())
    mangled = data.draw(mangled_configs(original))
    raw = data.draw(st.sampled_from([json.dumps(mangled), json.dumps(mangled)[:-3], "\udcff"]))
    (run / "config.json").write_bytes(raw.encode("utf-8", "surrogateescape"))
    before = _snapshot(here)
    for argv in (["eval", str(run), "--episodes", "1", "--intentional-episodes", "1"], ["video", str(run), "--strip"],
                 ["plot", str(run)], ["train", "--resume", str(run), "--steps", "600"]):
        code, err = _call(argv)
        assert "Traceback" not in err, (argv, mangled, err)
        if code != 0:
            assert _snapshot(here) == before, argv
            assert err.strip()
        elif argv[0] == "plot":
            before = _snapshot(here)  # a valid config: the plot was written
