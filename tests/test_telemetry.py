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


def test_each_mcap_channel_is_json_with_a_json_schema(tmp_path):
    with RunRecorder(tmp_path, rerun=False) as rec:
        _log(rec, "pi", 0, 0, 0)
    with open(tmp_path / "episodes.mcap", "rb") as f:
        summary = make_reader(f).get_summary()
    channels = {c.topic: c for c in summary.channels.values()}
    assert set(channels) == {STEP_TOPIC, EPISODE_TOPIC, TRAINING_TOPIC}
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
        for kind in ("biomarker", "stimulation", "cost", "shield"):
            assert rows[f"/{c}/{kind}/patient_1"] == 80, (c, kind)
    assert rows["/ppo_lag/lambda/patient_1"] == 80 and "/cdbs/lambda/patient_1" not in rows
    assert rows["/training/lambda"] == 1


def test_a_closed_recorder_refuses_further_steps(tmp_path):
    rec = RunRecorder(tmp_path, rerun=False)
    rec.close()
    rec.close()  # idempotent
    with pytest.raises(RuntimeError, match="closed"):
        _log(rec, "off", 0, 0, 0)
