"""experiments/ab_profile.py: its arguments, and its two phases run against a stand-in for
profile_step.py (a script that records what it was given), so no agent is compiled here."""

from __future__ import annotations

import json
import pathlib
import sys
import textwrap

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "experiments"))
import ab_profile  # noqa: E402

FAKE = textwrap.dedent('''
    import json, os, sys
    args = sys.argv[1:]
    if "--fail" in args:
        print("no such thing"); sys.exit(3)
    record = {"pythonpath": os.environ["PYTHONPATH"].split(os.pathsep)[0],
              "xla_flags": os.environ.get("XLA_FLAGS", ""),
              "preallocate": os.environ.get("XLA_PYTHON_CLIENT_PREALLOCATE"),
              "cache": os.environ["JAX_COMPILATION_CACHE_DIR"], "args": args}
    if "--compile-only" in args:
        with open(os.path.join(record["cache"], "compiled.jsonl"), "a") as f:
            f.write(json.dumps(record) + "\\n")
        sys.exit(0)
    out = args[args.index("--out") + 1]
    ms = 10.0 if "--unroll" not in args else 5.0
    record.update(device="fake", step_ms=ms, traced_wall_ms=ms, busy_ms_per_step=ms / 2,
                  kernels_per_step=7, idle_fraction=0.5, compile_s=0.1, by_part={"x": ms})
    with open(out, "w") as f:
        json.dump(record, f)
    print("profiled")
''')


@pytest.fixture
def fake_profile(tmp_path, monkeypatch):
    path = tmp_path / "fake_profile.py"
    path.write_text(FAKE)
    monkeypatch.setattr(ab_profile, "PROFILE", path)
    monkeypatch.setenv("JAX_COMPILATION_CACHE_DIR", str(tmp_path))
    monkeypatch.setenv("XLA_FLAGS", "--base_flag")
    monkeypatch.chdir(ROOT)  # the variants' `src` is the working tree's
    return tmp_path


def test_variants_are_compiled_then_profiled_alone(fake_profile, tmp_path):
    out = tmp_path / "ab"
    code = ab_profile.main(["--out", str(out), "--variant", "base=src", "--variant", "u15=src",
                            "--variant", "bad=src", "--args", "u15=--unroll 15",
                            "--args", "bad=--fail", "--xla-flags", "u15=--new_flag",
                            "--", "--part", "ac"])
    assert code == 1  # one variant failed; the others still ran
    lines = (tmp_path / "compiled.jsonl").read_text().splitlines()
    compiled = [json.loads(line) for line in lines]
    assert len(compiled) == 2  # base and u15; bad failed before it compiled
    assert all(c["preallocate"] == "false" for c in compiled)  # sharing the GPU
    assert all(c["pythonpath"] == str((ROOT / "src").resolve()) for c in compiled)

    summary = json.loads((out / "summary.json").read_text())
    rows = summary["variants"]
    assert summary["baseline"] == "base" and list(rows) == ["base", "u15", "bad"]
    assert rows["base"]["step_ms"] == 10.0 and rows["u15"]["step_ms"] == 5.0
    assert rows["base"]["step_ratio_to_first"] == 1.0 and rows["u15"]["step_ratio_to_first"] == 0.5
    assert rows["bad"]["error"].startswith("compile exited with 3") and "no such thing" in \
        rows["bad"]["error"]
    assert rows["bad"]["step_ratio_to_first"] is None

    u15 = json.loads((out / "u15.json").read_text())
    assert u15["args"] == ["--part", "ac", "--unroll", "15", "--out", str(out / "u15.json")]
    assert u15["xla_flags"] == "--base_flag --new_flag"
    assert u15["preallocate"] is None  # timed with the normal allocator
    base = json.loads((out / "base.json").read_text())
    assert base["xla_flags"] == "--base_flag" and base["cache"] == str(tmp_path)


def package_copy(root: pathlib.Path) -> pathlib.Path:
    (root / "twister_jax").mkdir(parents=True)
    (root / "twister_jax" / "__init__.py").write_text('"""A copy."""\n')
    return root


def test_a_variant_whose_package_is_shadowed_is_refused(fake_profile, tmp_path, monkeypatch,
                                                        capsys):
    src = package_copy(tmp_path / "copy")
    env = ab_profile.variant_env(str(src), "", str(tmp_path), True)
    assert ab_profile.imported_from(env) == str(src.resolve())
    # From a directory holding its own twister_jax/, `python -c` imports that one first.
    shadow = package_copy(tmp_path / "shadow")
    monkeypatch.chdir(shadow)
    assert ab_profile.main(["--out", str(tmp_path / "ab"), "--variant", f"a={src}"]) == 2
    assert f"imported from {shadow.resolve()}" in capsys.readouterr().err
    assert not (tmp_path / "compiled.jsonl").exists()  # nothing was compiled


@pytest.mark.parametrize("argv, message", [
    (["--variant", "a=src"], "--out"),
    (["--out", "o", "--variant", "a"], "NAME=VALUE"),
    (["--out", "o", "--variant", "a=src", "--variant", "a=src"], "given twice"),
    (["--out", "o", "--variant", "a=/nonexistent"], "not a source directory"),
    (["--out", "o", "--variant", "a=src", "--args", "b=--unroll 2"], "names no variant"),
    (["--out", "o", "--variant", "a=src", "--", "--out", "x"], "set by this script"),
    (["--out", "o", "--variant", "a=src", "--parallel", "-1"], "at least 0"),
])
def test_bad_arguments_are_refused(argv, message, capsys, monkeypatch):
    monkeypatch.chdir(ROOT)
    with pytest.raises(SystemExit) as info:
        ab_profile.parse_args(argv)
    assert info.value.code == 2
    assert message in capsys.readouterr().err
