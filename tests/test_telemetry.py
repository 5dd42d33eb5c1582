"""Telemetry: what a run logs can be read back, from finished and from killed runs."""

import json
import math
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from neuromod.telemetry import (
    EPISODE_TOPIC,
    LFP_TOPIC,
    PROGRAMMING_TOPIC,
    STEP_TOPIC,
    TRAINING_TOPIC,
    RunRecorder,
    is_complete,
    read_mcap,
    read_steps,
)

ROOT = Path(__file__).resolve().parents[1]
RERUN = Path(sys.executable).with_name("rerun")
COSTS = {"energy": 0.25, "side_effect": 0.0, "over_suppression": 1.0}
TRAINING_LINE = {  # a metrics.jsonl line, with the learner's field names (TRAINING_FIELDS)
    "update": 7,
    "env_steps": 2048,
    "lambda": {"energy": 0.3},
    "constraint_cost": {"energy": 0.4},
    "cost_per_step": {"energy": 0.4, "side_effect": 0.0},
    "episode_return": -1.5,
    "eval": None,
}


def _log(rec: RunRecorder, controller: str, patient: int, episode: int, i: int) -> None:
    rec.log_step(
        controller,
        patient,
        episode,
        t_s=0.02 * i,
        measured=np.nan if i % 7 == 3 else np.float32(1.0 + 0.01 * i),
        estimate=np.float64(0.9 + 0.01 * i),
        biomarker_true=1.1,
        proposed_ma=np.array([2.5, 0.5]),
        applied_ma=[np.float64(2.0), 0.5],
        costs={**COSTS, "energy": np.float32(0.25)},
        intervened=np.bool_(i % 4 == 0),
        distance_ma=0.5 if i % 4 == 0 else 0.0,
        fallback="sensor_nan" if i % 7 == 3 else None,
        lambdas={"energy": 0.1 * i} if controller == "ppo_lag" else None,
    )


def test_logged_steps_episodes_and_updates_read_back_unchanged(tmp_path):
    with RunRecorder(tmp_path, rerun=False) as rec:
        for c in ("cdbs", "ppo_lag"):
            for i in range(30):
                _log(rec, c, patient=3, episode=1, i=i)
            rec.log_episode(c, 3, 1, {"teed_pct_of_cdbs": np.float64(55.0), "n": np.int64(30)})
        rec.log_training(7, TRAINING_LINE)
    path = tmp_path / "episodes.mcap"
    assert is_complete(path) and not (tmp_path / "episodes.rrd").exists()

    topics = [t for t, _ in read_mcap(path)]
    assert topics.count(STEP_TOPIC) == 60 and topics.count(EPISODE_TOPIC) == 2
    steps = read_steps(path, controller="ppo_lag")
    assert [s["step"] for s in steps] == list(range(30))
    s = steps[12]
    assert s["controller"] == "ppo_lag" and s["patient"] == 3 and s["episode"] == 1
    assert s["t_s"] == pytest.approx(0.24) and s["measured"] == pytest.approx(1.12, rel=1e-6)
    assert math.isnan(steps[3]["measured"]) and steps[3]["fallback"] == "sensor_nan"
    assert s["proposed_ma"] == [2.5, 0.5] and s["applied_ma"] == [2.0, 0.5]
    assert s["costs"] == COSTS and s["lambdas"] == {"energy": pytest.approx(1.2)}
    assert steps[0]["intervened"] is True and steps[1]["intervened"] is False
    assert read_steps(path, controller="cdbs")[0]["lambdas"] is None

    episode = next(m for t, m in read_mcap(path) if t == EPISODE_TOPIC)
    assert episode["summary"] == {"teed_pct_of_cdbs": 55.0, "n": 30}
    training = next(m for t, m in read_mcap(path, topics=[TRAINING_TOPIC]))
    assert training == {**TRAINING_LINE, "update": 7}


def test_the_programming_session_is_logged_hold_by_hold_with_the_program_last(tmp_path):
    import jsonschema

    from neuromod.programming import Program
    from neuromod.telemetry.mcap_log import PROGRAMMING_SCHEMA

    holds = [
        {
            "phase": "ascend",
            "channel": 0,
            "amplitude_ma": a,
            "biomarker": 1.0 - a / 4,
            "reported": a > 1,
        }
        for a in (0.0, 0.5, 1.0, 1.5)
    ] + [
        {
            "phase": "at_upper",
            "channel": None,
            "amplitude_ma": [0.9],
            "biomarker": 0.7,
            "reported": False,
        }
    ]
    prog = Program.from_record({"window_ma": [[0.5, 0.9]], "cdbs_ma": [0.75]}, patient_id=4)
    prog.holds = [holds]
    with RunRecorder(tmp_path, rerun=False) as rec:
        rec.log_programming(prog)
    msgs = [m for t, m in read_mcap(tmp_path / "episodes.mcap") if t == PROGRAMMING_TOPIC]
    assert [m["hold"] for m in msgs] == list(range(5)) and all(m["patient"] == 4 for m in msgs)
    for m in msgs:
        jsonschema.validate(m, PROGRAMMING_SCHEMA)
    assert "program" not in msgs[0] and msgs[-1]["program"]["window_ma"] == [
        [0.5, 0.8999999761581421]
    ]


def test_each_mcap_channel_is_json_with_a_json_schema(tmp_path):
    with RunRecorder(tmp_path, rerun=False) as rec:
        _log(rec, "pi", 0, 0, 0)
    with open(tmp_path / "episodes.mcap", "rb") as f:
        summary = make_reader(f).get_summary()
    channels = {c.topic: c for c in summary.channels.values()}
    assert set(channels) == {
        STEP_TOPIC,
        EPISODE_TOPIC,
        TRAINING_TOPIC,
        LFP_TOPIC,
        PROGRAMMING_TOPIC,
    }
    step = next(m for _t, m in read_mcap(tmp_path / "episodes.mcap"))
    for topic, channel in channels.items():
        schema = summary.schemas[channel.schema_id]
        assert channel.message_encoding == "json" and schema.encoding == "jsonschema", topic
        if topic == STEP_TOPIC:
            assert set(json.loads(schema.data)["required"]) == set(step)


def test_reading_a_cut_file_returns_a_prefix_of_the_messages(tmp_path):
    with RunRecorder(tmp_path, rerun=False, flush_interval_s=10.0) as rec:
        for i in range(400):
            _log(rec, "pi", 0, 0, i)
            if i % 50 == 49:
                rec.flush()
    data = (tmp_path / "episodes.mcap").read_bytes()
    cut = tmp_path / "cut.mcap"
    previous = 0
    for n in [0, 5, 8, 100, *range(200, len(data), max(1, len(data) // 60))]:
        cut.write_bytes(data[:n])
        steps = read_steps(cut)
        assert [s["step"] for s in steps] == list(range(len(steps)))
        assert len(steps) >= previous
        previous = len(steps)
        assert not is_complete(cut)
    assert previous >= 350


CHILD = textwrap.dedent(
    """
    import sys, time
    from neuromod.telemetry import RunRecorder
    rec = RunRecorder(sys.argv[1], rerun=True, flush_interval_s=float(sys.argv[2]))
    i = 0
    while True:
        rec.log_step("dual_threshold", 0, 0, 0.02 * i, 1.0, 1.0, 1.0, [1.0], [1.0],
                     {"energy": 0.1}, False, 0.0, None, None)
        i += 1
        print(i, flush=True)
        time.sleep(0.002)
    """
)


def test_sigkill_loses_at_most_the_last_flush_interval_of_steps(tmp_path):
    interval = 0.25
    proc = subprocess.Popen(
        [sys.executable, "-c", CHILD, str(tmp_path), str(interval)],
        stdout=subprocess.PIPE,
        text=True,
        cwd=ROOT,
    )
    logged, stamps = 0, {}
    try:
        for line in proc.stdout:
            logged = int(line)
            stamps[logged] = time.monotonic()
            if logged >= 800:
                break
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
    assert proc.returncode == -signal.SIGKILL
    steps = read_steps(tmp_path / "episodes.mcap")
    assert not is_complete(tmp_path / "episodes.mcap")
    assert [s["step"] for s in steps] == list(range(len(steps)))
    # Everything logged more than one interval (plus scheduling slack) before the kill is there.
    killed_at = stamps[logged]
    safe = max(k for k, t in stamps.items() if t <= killed_at - interval - 0.4)
    assert len(steps) >= safe, (len(steps), safe, logged)
    # The killed .rrd has no footer but is otherwise a valid recording.
    out = subprocess.run(
        [str(RERUN), "rrd", "verify", "--check-footers", "false", str(tmp_path / "episodes.rrd")],
        capture_output=True,
        text=True,
    )
    assert out.returncode == 0, out.stderr


def test_finished_rrd_passes_rerun_verify_and_has_entities_per_controller(tmp_path):
    from rerun.chunk import RrdReader

    with RunRecorder(tmp_path) as rec:
        for c in ("cdbs", "ppo_lag"):
            for ep in range(2):
                for i in range(40):
                    _log(rec, c, patient=1, episode=ep, i=i)
                rec.log_episode(c, 1, ep, {"teed_pct_of_cdbs": 50.0})
        rec.log_training(1, TRAINING_LINE)
    rrd = tmp_path / "episodes.rrd"
    out = subprocess.run([str(RERUN), "rrd", "verify", str(rrd)], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr

    reader = RrdReader(str(rrd))
    assert reader.blueprints(), "the layout travels with the recording"
    rows: dict[str, int] = {}
    for chunk in reader.store().stream():
        if not chunk.is_static:
            rows[chunk.entity_path] = rows.get(chunk.entity_path, 0) + chunk.num_rows
    for c in ("cdbs", "ppo_lag"):
        for kind in ("biomarker", "stimulation", "cost", "shield/distance", "shield/intervened"):
            assert rows[f"/{c}/{kind}/patient_1"] == 80, (c, kind)
        assert f"/{c}/shield/patient_1" not in rows  # distance and flag: separate entities
    assert rows["/ppo_lag/lambda/patient_1"] == 80 and "/cdbs/lambda/patient_1" not in rows
    assert rows["/training/lambda"] == 1


def _step_message(patient: int, episode: int, i: int) -> dict:
    """A /step message as RunRecorder hands it to RerunView: period ``i`` (0-based)."""
    return {
        "controller": "cdbs",
        "patient": patient,
        "episode": episode,
        "step": i,
        "t_s": 0.02 * (i + 1),
        "measured": 1.0,
        "estimate": 1.0,
        "biomarker_true": 1.0,
        "proposed_ma": [2.0],
        "applied_ma": [1.5],
        "costs": {"energy": 0.1},
        "intervened": i % 3 == 0,
        "distance_ma": 0.5 if i % 3 == 0 else 0.0,
        "fallback": None,
        "lambdas": None,
    }


def _series(rrd: Path, entity: str) -> tuple[np.ndarray, list[list[float]], int]:
    """An entity's time column (s), its rows of scalars in time order, and its chunk count."""
    from rerun.chunk import RrdReader

    t: list[float] = []
    rows: list[list[float]] = []
    chunks = 0
    for ch in RrdReader(str(rrd)).stream():
        if ch.entity_path != entity or ch.is_static:
            continue
        chunks += 1
        rb = ch.to_record_batch()
        t += [d.total_seconds() for d in rb.column("time").to_pylist()]
        rows += [
            [np.nan if v is None else v for v in r]
            for r in rb.column("Scalars:scalars").to_pylist()
        ]
    order = np.argsort(t, kind="stable")
    return np.asarray(t)[order], [rows[i] for i in order], chunks


def _static_names(rrd: Path, entity: str) -> list[str]:
    from rerun.chunk import RrdReader

    for ch in RrdReader(str(rrd)).stream():
        if ch.entity_path == entity and ch.is_static:
            return ch.to_record_batch().column("SeriesLines:names").to_pylist()[0]
    raise AssertionError(f"{entity}: no SeriesLines")


def test_rrd_holds_the_lfp_in_columns_and_the_shield_flag_on_its_own_entity(tmp_path):
    from rerun.chunk import RrdReader

    from neuromod.telemetry.rerun_view import RerunView

    rate, spp, periods = 500.0, 10, 150  # the linear model's LFP rate: 3 s an episode
    rng = np.random.default_rng(0)
    lfp = rng.standard_normal((2, 2, periods * spp))  # (episode, patient, sample)
    lfp[0, 0, 17] = np.nan  # a dropout stays a gap
    rrd = tmp_path / "episodes.rrd"
    view = RerunView(rrd)
    for ep in range(2):
        for i in range(periods):
            for p in range(2):
                view.add_step(_step_message(p, ep, i))
            # patient 0: one period at a time, as the loop senses it
            view.add_lfp("cdbs", 0, ep, i * 0.02, lfp[ep, 0, i * spp : (i + 1) * spp], rate)
            if i == periods // 2:
                view.flush()
        view.add_lfp("cdbs", 1, ep, 0.0, lfp[ep, 1], rate)  # patient 1: a whole episode at once
    view.add_lfp("ppo_lag", 0, 0, 0.0, np.ones((5, 2)), rate)  # two channels
    with pytest.raises(ValueError, match="rate_hz"):
        view.add_lfp("cdbs", 0, 1, 0.0, np.ones(3), 0.0)
    with pytest.raises(ValueError, match="channels"):
        view.add_lfp("cdbs", 0, 1, 0.0, np.ones((3, 2)), rate)
    view.close()

    n = 2 * periods * spp
    for p in range(2):
        t, rows, chunks = _series(rrd, f"/cdbs/lfp/patient_{p}")
        assert len(rows) == n and all(len(r) == 1 for r in rows)  # every sample, one per row
        np.testing.assert_array_equal(np.ravel(rows), np.concatenate(lfp[:, p]))
        # one sample every 2 ms, episode 1 right after episode 0 (end to end, as the steps)
        np.testing.assert_allclose(t, np.arange(n) / rate, atol=1e-6)
        assert chunks <= 4, chunks  # sent as columns: a chunk per flush, not one per sample
        assert _static_names(rrd, f"/cdbs/lfp/patient_{p}") == ["lfp"]
    _, rows, _ = _series(rrd, "/ppo_lag/lfp/patient_0")
    assert rows == [[1.0, 1.0]] * 5
    assert _static_names(rrd, "/ppo_lag/lfp/patient_0") == ["lfp[0]", "lfp[1]"]

    # The shield: the distance (mA) and the intervention flag are entities of their own.
    t_d, dist, _ = _series(rrd, "/cdbs/shield/distance/patient_0")
    t_i, flag, _ = _series(rrd, "/cdbs/shield/intervened/patient_0")
    expected = [0.5 if i % 3 == 0 else 0.0 for i in range(periods)] * 2
    assert dist == [[d] for d in expected]
    assert flag == [[float(d > 0)] for d in expected]
    np.testing.assert_array_equal(t_d, t_i)
    # The runner's t_s is a period's end (0.02 .. 3.0 s): episode 1 starts at 3 s, no gap, in
    # step with the LFP (sample periods * spp is at 3 s too).
    np.testing.assert_allclose(t_d, 0.02 * (np.arange(2 * periods) + 1), atol=1e-6)
    assert _static_names(rrd, "/cdbs/shield/distance/patient_0") == ["distance_ma"]
    assert _static_names(rrd, "/cdbs/shield/intervened/patient_0") == ["intervened"]
    entities = {ch.entity_path for ch in RrdReader(str(rrd)).stream()}
    assert "/cdbs/shield/patient_0" not in entities

    # ... and the layout plots them on separate axes, with an LFP view.
    reader = RrdReader(str(rrd))
    layouts = []
    for bp in reader.blueprints():
        origins = set()
        for ch in reader.stream(store=bp):
            rb = ch.to_record_batch()
            if "ViewBlueprint:space_origin" in rb.schema.names:
                origins.update(
                    o for r in rb.column("ViewBlueprint:space_origin").to_pylist() for o in r or []
                )
        layouts.append(origins)
    assert all("/cdbs/shield" not in o for o in layouts)
    wanted = {"/cdbs/shield/distance", "/cdbs/shield/intervened", "/cdbs/lfp", "/ppo_lag/lfp"}
    assert any(wanted <= o for o in layouts), layouts


def test_the_sensed_lfp_reaches_the_mcap_log_sample_for_sample(tmp_path):
    rate, spp = 500.0, 10
    lfp = np.random.default_rng(3).standard_normal((6, spp))
    lfp[2] = np.nan  # a dropout: null in JSON, NaN again when read
    with RunRecorder(tmp_path, rerun=False) as rec:
        for i in range(6):
            _log(rec, "pi", 0, 0, i)
            rec.log_lfp("pi", 0, 0, 0.02 * i, lfp[i], rate, "uV")
        rec.log_lfp("pi", 1, 0, 0.0, np.ones((3, 2)), rate)  # two channels, no step yet
        with pytest.raises(ValueError, match="rate_hz"):
            rec.log_lfp("pi", 0, 0, 0.0, lfp[0], float("nan"))
        with pytest.raises(ValueError, match="samples"):
            rec.log_lfp("pi", 0, 0, 0.0, np.ones((2, 2, 2)), rate)
        with pytest.raises(ValueError, match="t_s"):
            rec.log_lfp("pi", 0, 0, float("inf"), lfp[0], rate)
    msgs = [m for _t, m in read_mcap(tmp_path / "episodes.mcap", topics=[LFP_TOPIC])]
    assert len(msgs) == 7
    for i, m in enumerate(msgs[:6]):
        assert (m["controller"], m["patient"], m["step"], m["unit"]) == ("pi", 0, i, "uV")
        assert m["t_s"] == pytest.approx(0.02 * i) and m["rate_hz"] == rate
        got = np.array([np.nan if v is None else v for v in m["samples"][0]])
        np.testing.assert_array_equal(got, lfp[i])  # float64, exact
    two = msgs[6]
    assert "step" not in two and two["unit"] == "a.u." and two["samples"] == [[1.0] * 3] * 2


def test_a_closed_recorder_refuses_further_steps(tmp_path):
    rec = RunRecorder(tmp_path, rerun=False)
    rec.close()
    rec.close()  # idempotent
    with pytest.raises(RuntimeError, match="closed"):
        _log(rec, "off", 0, 0, 0)
