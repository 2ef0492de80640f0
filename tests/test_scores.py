"""`twister_jax.scores`: grouping of finished runs, their scores and the benchmark summaries."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest

from twister_jax import scores


def write_run(root, name, env, seed, steps, return_mean, preset="atari100k", final=True,
              **config):
    logdir = root / name
    logdir.mkdir(parents=True)
    root = os.path.realpath(root)
    cfg = {"env": env, "seed": seed, "steps": steps, "preset": preset, "logdir": str(logdir),
           "agent": {"width": 64}, **config}
    (logdir / "config.json").write_text(json.dumps(cfg))
    if final:
        (logdir / "final.json").write_text(json.dumps(
            {"env": env, "seed": seed, "agent_steps": steps, "updates": steps,
             "return_mean": return_mean, "return_std": 1.0, "episodes": 100, "final": True}))
    return str(logdir)


def test_the_paper_summaries_come_out_of_its_tables():
    """The paper's per-game columns give its stated means: Atari 100k 162 % mean, 77 % median,
    12 games above human; DMC 801.8 mean, 907.6 median."""
    atari = [{"env": f"atari:{g}", "preset": "atari100k", "agent_steps": 100_000,
              "human_normalized": 0.0,
              "paper_human_normalized": scores.human_normalized_score(g, s)}
             for g, s in scores.PAPER_ATARI100K.items()]
    s = scores.benchmark_summary("atari", atari)
    assert (len(s["tasks"]), s["of"]) == (26, 26)
    assert round(100 * s["paper_mean"]) == 162 and round(100 * s["paper_median"]) == 77
    assert s["paper_superhuman"] == 12
    dmc = [{"env": f"dmc:{t}", "preset": "dmc", "agent_steps": 500_000, "return_mean": v,
            "paper": v}
           for t, v in scores.PAPER_DMC.items()]
    s = scores.benchmark_summary("dmc", dmc)
    assert (len(s["tasks"]), s["of"]) == (20, 20)
    assert round(s["paper_mean"], 1) == 801.8 and round(s["paper_median"], 1) == 907.6
    assert s["mean"] == s["paper_mean"]


def test_runs_are_grouped_and_scored(tmp_path):
    write_run(tmp_path, "pong-0", "atari:pong", 0, 100_000, 18.0)
    write_run(tmp_path, "pong-1", "atari:pong", 1, 100_000, 12.0)
    write_run(tmp_path / "smoke", "pong-debug", "atari:pong", 0, 300, -21.0, preset="debug")
    write_run(tmp_path, "breakout-0", "atari:breakout", 0, 100_000, 30.0)
    write_run(tmp_path, "walker-3", "dmc:walker_run", 3, 500_000, 650.0, preset="dmc")
    write_run(tmp_path, "catch-0", "builtin:catch", 0, 1800, 1.0, preset="debug")
    unfinished = write_run(tmp_path, "pong-2", "atari:pong", 2, 100_000, 0.0, final=False)
    result = scores.summarise([str(tmp_path)])
    by_key = {(g["env"], g["preset"]): g for g in result["groups"]}
    assert list(by_key) == [("atari:breakout", "atari100k"), ("atari:pong", "atari100k"),
                            ("atari:pong", "debug"), ("builtin:catch", "debug"),
                            ("dmc:walker_run", "dmc")]
    pong = by_key["atari:pong", "atari100k"]
    assert pong["seeds"] == [0, 1] and pong["returns"] == [18.0, 12.0]
    assert pong["return_mean"] == 15.0 and pong["return_std"] == 3.0  # ddof 0
    assert pong["paper"] == 20 and pong["agent_steps"] == 100_000
    assert pong["human_normalized"] == pytest.approx((15 + 21) / 36)
    assert pong["paper_human_normalized"] == pytest.approx((20 + 21) / 36)
    assert "warnings" not in pong
    assert by_key["atari:pong", "debug"]["human_normalized"] == 0.0  # the random score
    assert "paper" not in by_key["builtin:catch", "debug"]
    assert "human_normalized" not in by_key["dmc:walker_run", "dmc"]
    assert result["unfinished"] == [{"logdir": unfinished, "why": "no final.json",
                                     "unfinished": True}]
    assert result["unreadable"] == []
    # The summaries take the benchmark preset's groups only: not the debug run of Pong.
    atari = result["atari"]
    assert atari["tasks"] == ["breakout", "pong"] and atari["of"] == 26
    breakout = (30 - 2) / (30 - 2)
    assert atari["mean"] == pytest.approx((breakout + 1) / 2) and atari["superhuman"] == 0
    paper = np.array([(35 - 2) / 28, 41 / 36])
    assert atari["paper_mean"] == pytest.approx(paper.mean())
    assert atari["paper_median"] == pytest.approx(np.median(paper))
    assert atari["paper_superhuman"] == 2 and atari["fewer_steps"] == []
    assert result["dmc"]["mean"] == 650.0 and result["dmc"]["paper_mean"] == 711.2
    assert result["dmc"]["paper_agent_steps"] == 500_000 and result["dmc"]["fewer_steps"] == []


def test_summary_median_and_fewer_steps(tmp_path):
    """Three games: the median is the middle one's (not the mean); one at half the budget."""
    write_run(tmp_path, "pong", "atari:pong", 0, 100_000, -3.0)  # (-3 + 21) / 36 = 0.5
    write_run(tmp_path, "boxing", "atari:boxing", 0, 100_000, 24.0)  # 24 / 12 = 2
    write_run(tmp_path, "freeway", "atari:freeway", 0, 50_000, 3.0)  # 3 / 30 = 0.1
    s = scores.summarise([str(tmp_path)])["atari"]
    assert s["tasks"] == ["boxing", "freeway", "pong"]
    assert s["mean"] == pytest.approx(2.6 / 3) and s["median"] == pytest.approx(0.5)
    assert s["superhuman"] == 1 and s["fewer_steps"] == ["freeway"]
    paper = [(88 - 0) / 12, 32 / 30, 41 / 36]
    assert s["paper_median"] == pytest.approx(np.median(paper))
    text = scores.format_summary(scores.summarise([str(tmp_path)]))
    assert "3 of 26" in text and "(freeway at fewer agent steps than the paper's 100,000)" in text


def test_alias_links_and_runs_trained_on(tmp_path):
    """`jamesbond` is scored as `james_bond`; a run linked in is found, and found once; a run
    whose final.json is below its config's --steps is unfinished."""
    write_run(tmp_path / "runs", "jb", "atari:jamesbond", 0, 100_000, 303.0)
    elsewhere = write_run(tmp_path / "elsewhere", "jb2", "atari:james_bond", 1, 100_000, 29.0)
    os.symlink(elsewhere, tmp_path / "runs" / "link")
    os.symlink(tmp_path / "runs", tmp_path / "runs" / "cycle")
    on = write_run(tmp_path / "runs", "on", "atari:pong", 0, 100_000, 9.0)
    config = json.loads((tmp_path / "runs" / "on" / "config.json").read_text())
    (tmp_path / "runs" / "on" / "config.json").write_text(json.dumps({**config,
                                                                      "steps": 200_000}))
    cwd = os.getcwd()
    os.chdir(tmp_path)
    try:  # the same directory by a relative and an absolute path
        result = scores.summarise(["runs", str(tmp_path / "runs")])
    finally:
        os.chdir(cwd)
    (group,) = result["groups"]
    assert group["env"] == "atari:james_bond" and group["seeds"] == [0, 1]
    assert group["returns"] == [303.0, 29.0] and group["paper"] == 573
    assert "warnings" not in group  # the two spellings are one config
    assert group["human_normalized"] == pytest.approx((166 - 29) / (303 - 29))
    assert result["atari"]["tasks"] == ["james_bond"]
    assert result["unfinished"] == [{"logdir": on, "unfinished": True, "why": (
        "final.json is at agent step 100,000 of --steps 200,000 (trained on since)")}]


BAD_FILES = {
    "config not JSON": ("config.json", "{", "config.json cannot be read"),
    "config a list": ("config.json", "[]", "config.json is not a run's config"),
    "final a list": ("final.json", "[1, 2]", "final.json cannot be read, or is not"),
    "final cut short": ("final.json", '{"env": ', "final.json cannot be read, or is not"),
    "no seed": ("final.json", {"seed": None}, "lacks a valid env, seed"),
    "seed a string": ("final.json", {"seed": "1"}, "lacks a valid env, seed"),
    "env without family": ("final.json", {"env": "pong"}, "lacks a valid env, seed"),
    "steps a string": ("final.json", {"agent_steps": "1e5"}, "lacks a valid env, seed"),
    "NaN return": ("final.json", {"return_mean": float("nan")}, "(a finite number)"),
}


@pytest.mark.parametrize("name, content, why", BAD_FILES.values(), ids=BAD_FILES.keys())
def test_unreadable_runs_are_listed_not_scored(tmp_path, name, content, why):
    write_run(tmp_path, "good", "atari:pong", 1, 100_000, 10.0)
    bad = write_run(tmp_path, "bad", "atari:pong", 0, 100_000, 20.0)
    path = tmp_path / "bad" / name
    if isinstance(content, dict):
        content = json.dumps({**json.loads(path.read_text()), **content})
    path.write_text(content)
    result = scores.summarise([str(tmp_path)])
    assert [g["seeds"] for g in result["groups"]] == [[1]]
    (skipped,) = result["unreadable"]
    assert skipped["logdir"] == bad and why in skipped["why"] and not skipped["unfinished"]
    assert f"unreadable, left out: {bad}: " in scores.format_summary(result)


def test_warnings_and_a_skipped_summary(tmp_path):
    write_run(tmp_path, "a", "atari:pong", 0, 100_000, 10.0)
    write_run(tmp_path, "b", "atari:pong", 0, 100_000, 14.0, env_workers=2)  # may differ
    write_run(tmp_path, "c", "atari:pong", 1, 100_000, 14.0, agent={"width": 96})
    write_run(tmp_path, "d", "atari:pong", 2, 50_000, 5.0)
    result = scores.summarise([str(tmp_path / "a"), str(tmp_path)])  # a found twice: once
    pong = [g for g in result["groups"] if g["agent_steps"] == 100_000]
    assert len(pong) == 1 and pong[0]["seeds"] == [0, 0, 1]
    assert pong[0]["warnings"] == ["seed 0 run more than once",
                                   "its runs differ in --agent.width"]
    assert result["atari"] == {"skipped": "pong has runs of the atari100k preset at several "
                                          "step counts"}
    text = scores.format_summary(result)
    assert "warning: atari:pong (atari100k, 100,000 steps): seed 0 run more than once" in text
    assert "Atari 100k: no summary: pong has runs" in text


def test_cli(tmp_path, capsys):
    write_run(tmp_path, "pong-0", "atari:pong", 0, 100_000, 19.0)
    write_run(tmp_path, "walker-0", "dmc:walker_run", 0, 500_000, 700.0, preset="dmc")
    write_run(tmp_path, "walker-1", "dmc:walker_run", 1, 500_000, 600.0, preset="dmc",
              final=False)
    out = tmp_path / "scores.json"
    assert scores.main([str(tmp_path), "--out", str(out)]) == 0
    text = capsys.readouterr().out
    rows = {line.split()[0]: line.split() for line in text.splitlines()}
    assert rows["atari:pong"] == ["atari:pong", "atari100k", "100,000", "1", "19.0", "+-", "0.0",
                                  "20", "1.111", "1.139"]
    assert ("Atari 100k (atari100k preset, 1 of 26), human-normalised: mean 111.1%, median "
            "111.1%, 1 above human; the paper on the same: 113.9%, 113.9%, 1") in text
    assert ("DMC (dmc preset, 1 of 20), return: mean 700.0, median 700.0; the paper on the "
            "same: 711.2, 711.2") in text
    walker = os.path.realpath(tmp_path / "walker-1")
    assert f"unfinished, left out: {walker}: no final.json" in text
    saved = json.loads(out.read_text())
    assert saved == json.loads(json.dumps(scores.summarise([str(tmp_path)])))


@pytest.mark.parametrize("run, args, expected", [
    (False, lambda p: [str(p / "missing")], "is not a directory"),
    (False, lambda p: [str(p)], "no run directory (one with a config.json) under"),
    (True, lambda p: [str(p), "--out", str(p / "no" / "such.json")],
     "/no/such.json: No such file or directory"),
], ids=["missing", "empty", "out unwritable"])
def test_cli_refuses_bad_paths(tmp_path, capsys, run, args, expected):
    if run:
        write_run(tmp_path, "pong-0", "atari:pong", 0, 100_000, 19.0)
    assert scores.main(args(tmp_path)) == 2
    captured = capsys.readouterr()
    err = captured.err
    assert captured.out == ""
    assert err.startswith("error: ") and expected in err and err.count("\n") == 1
