"""benchmarks/same_numbers.py: the refactor check that two runs' summaries agree."""

from __future__ import annotations

import json
import math

from benchmarks.same_numbers import compare, main


def _summary(beta: float, wall_s: float) -> dict:
    return {
        "scenario": "quickstart",
        "seed": 0,
        "complete": True,
        "timing": {"wall_s": wall_s},
        "controllers": {
            "pi": {"biomarker_pct_of_off": {"mean": beta, "ci95": [beta - 1, beta + 1]}}
        },
        "training": {"wall_s": wall_s, "checkpoint": f"/tmp/run{wall_s}/ckpt.pt", "updates": 40},
    }


def test_a_changed_number_is_a_difference_and_the_clock_is_not():
    assert compare(_summary(60.0, 10.0), _summary(60.0, 99.0)) == []
    diffs = compare(_summary(60.0, 10.0), _summary(60.0 + 1e-12, 10.0))
    assert [d["path"] for d in diffs] == [
        "controllers.pi.biomarker_pct_of_off.ci95[0]",
        "controllers.pi.biomarker_pct_of_off.ci95[1]",
        "controllers.pi.biomarker_pct_of_off.mean",
    ]
    # NaN equals NaN; a key on one side only is a difference
    assert compare(_summary(math.nan, 1.0), _summary(math.nan, 2.0)) == []
    extra = _summary(60.0, 1.0)
    extra["controllers"]["off"] = {"reward": {"mean": -1.0}}
    assert [d["path"] for d in compare(_summary(60.0, 1.0), extra)] == [
        "controllers.off.reward.mean"
    ]


def test_the_script_reads_two_run_directories(tmp_path, capsys):
    for name, beta in (("a", 60.0), ("b", 61.0)):
        (tmp_path / name).mkdir()
        (tmp_path / name / "summary.json").write_text(json.dumps(_summary(beta, 1.0)))
    out = main([str(tmp_path / "a"), str(tmp_path / "b"), "--out", str(tmp_path / "r.json")])
    assert not out["identical"] and out["differences"] == 3
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["differences"] == 3
    assert json.loads((tmp_path / "r.json").read_text())["identical"] is False
