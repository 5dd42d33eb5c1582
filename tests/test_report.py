"""The safety report: verdicts derived correctly, figures embedded, partial runs said so."""

import json
import re
from pathlib import Path

import numpy as np
import pytest

from neuromod.report import FAIL, NO_DATA, PASS, UNCERTAIN, build_report, load_run
from neuromod.runner import _add_budgets, mean_ci95
from neuromod.telemetry import RunRecorder
from safety import StimulationLimits
from safety.shield import Shield

CONTROLLERS = ("off", "cdbs", "single_threshold", "dual_threshold", "pi", "ppo_lag")
BUDGETS = {"energy": 0.5, "side_effect": 0.02, "over_suppression": 0.05}
SCENARIO = """name = "synthetic"
seed = 7

[patients]
model = "toy"
held_out = {n}

[limits]
amplitude_ma = [0.0, 3.0]
pulse_width_us = 60
ramp_up_ma_per_s = 5.0
ramp_down_ma_per_s = 10.0

[budgets]
energy = 0.5
side_effect = 0.02
over_suppression = 0.05
"""


def _ci(x: list[float]) -> dict:
    return mean_ci95(x)  # the runner's statistics


LFP_RATE_HZ = 500.0


def make_run(
    run_dir: Path, n_patients: int = 3, steps: int = 250, seed: int = 7, lfp: bool = False
) -> Path:
    """A synthetic run directory: a toy beta model under six controllers, a real shield,
    telemetry through RunRecorder, and a summary.json/metrics.jsonl in the runner's schema.
    ``lfp``: also log a sensed LFP per step (a 20 Hz rhythm scaled by the true biomarker plus
    noise, in uV at LFP_RATE_HZ, NaN in a dropout), as the runner does."""
    run_dir = Path(run_dir)
    dt = 0.02
    limits = StimulationLimits(amplitude_ma=(0.0, 3.0), ramp_up_ma_per_s=5.0)
    shield = Shield(limits, dt)
    per: dict[str, dict[str, list[float]]] = {c: {} for c in CONTROLLERS}
    off_beta: dict[int, float] = {}
    with RunRecorder(run_dir, rerun=False) as rec:
        for c in CONTROLLERS:
            for p in range(n_patients):
                rng = np.random.default_rng([seed, p])
                b0 = rng.uniform(0.8, 1.2)
                noise = np.random.default_rng([seed, p, 1])
                lfp_noise = np.random.default_rng([seed, p, 2])
                x, est, u_prev, integral = 0.0, b0, np.zeros(1), 0.0
                lam = {k: 0.0 for k in BUDGETS}
                true_sum = energy = side = over = inter = 0.0
                for i in range(steps):
                    x = 0.97 * x + 0.25 * rng.standard_normal()
                    true = b0 * np.exp(0.35 * x) * (1 - 0.28 * u_prev[0])
                    z = true + 0.1 * noise.standard_normal()
                    z = np.nan if noise.random() < 0.05 else z
                    est = est if np.isnan(z) else 0.8 * est + 0.2 * z
                    if c == "off":
                        u = 0.0
                    elif c == "cdbs":
                        u = 2.5
                    elif c == "single_threshold":
                        u = 3.0 if est > b0 else 0.0
                    elif c == "dual_threshold":
                        u = u_prev[0] + (0.3 if est > 1.1 * b0 else -0.3 if est < 0.8 * b0 else 0)
                    elif c == "pi":
                        integral = float(np.clip(integral + dt * (est - 0.6 * b0) / 0.2, 0, 3))
                        u = 0.23 * 10 * (est - 0.6 * b0) + integral
                    else:
                        u = 1.6 + 1.5 * (est - 0.7 * b0) + 0.4 * noise.standard_normal()
                        u = np.nan if noise.random() < 0.01 else u
                        lam = {k: v + 0.002 for k, v in lam.items()}
                    proposed = np.array([u])
                    applied, record = shield.project(proposed, u_prev)
                    applied = applied[0]
                    fb = int(record.fallback[0])
                    costs = {
                        "energy": float((applied[0] / 2.5) ** 2),
                        "side_effect": float(applied[0] > 2.6),
                        "over_suppression": float(true < 0.25 * b0),
                    }
                    rec.log_step(
                        c,
                        p,
                        0,
                        t_s=i * dt,
                        measured=z,
                        estimate=est,
                        biomarker_true=true,
                        proposed_ma=proposed,
                        applied_ma=applied,
                        costs=costs,
                        intervened=bool(record.intervened[0]),
                        distance_ma=float(record.distance[0]),
                        fallback=None if fb == 0 else "proposal_not_finite",
                        lambdas=lam if c == "ppo_lag" else None,
                    )
                    if lfp:
                        spp = round(dt * LFP_RATE_HZ)
                        ts = i * dt + np.arange(spp) / LFP_RATE_HZ
                        trace = 10.0 * true * np.sin(2 * np.pi * 20.0 * ts)
                        trace = trace + 2.0 * lfp_noise.standard_normal(spp)
                        trace = np.full(spp, np.nan) if np.isnan(z) else trace
                        rec.log_lfp(c, p, 0, i * dt, trace, LFP_RATE_HZ, "uV")
                    u_prev = applied
                    true_sum += true
                    energy += costs["energy"]
                    side += costs["side_effect"]
                    over += costs["over_suppression"]
                    inter += bool(record.intervened[0])
                if c == "off":
                    off_beta[p] = true_sum / steps
                row = per[c]
                row.setdefault("biomarker_pct_of_off", []).append(
                    100 * true_sum / steps / off_beta[p]
                )
                row.setdefault("teed_pct_of_cdbs", []).append(100 * energy / steps)
                row.setdefault("time_in_window_pct", []).append(100 - 100 * over / steps)
                row.setdefault("hard_limit_violations", []).append(0.0)
                row.setdefault("shield_interventions", []).append(inter)
                row.setdefault("shield_interventions_pct", []).append(100 * inter / steps)
                row.setdefault("shield_mean_distance_ma", []).append(0.1 * inter / steps)
                row.setdefault("side_effect_rate", []).append(side / steps)
                for k, v in (("energy", energy), ("side_effect", side), ("over_suppression", over)):
                    row.setdefault(k, []).append(v / steps)
                rec.log_episode(c, p, 0, {"steps": steps})
    controllers = {}
    for c, rows in per.items():
        entry = {k: _ci(v) for k, v in rows.items()}
        _add_budgets(entry, BUDGETS)
        entry["n_patients"] = n_patients
        if c == "ppo_lag":
            entry["lambda_trajectory"] = [[u, {"energy": 0.05 * u}] for u in range(5)]
        controllers[c] = entry
    summary = {
        "scenario": "synthetic",
        "seed": seed,
        "complete": True,
        "neuromod_version": "0.1.0",
        "cost_names": list(BUDGETS),
        "budgets": BUDGETS,
        "limits": limits.as_dict(),
        "controllers": controllers,
    }
    (run_dir / "summary.json").write_text(json.dumps(summary, indent=2))
    (run_dir / "scenario.toml").write_text(SCENARIO.format(n=n_patients))
    (run_dir / "training").mkdir(exist_ok=True)
    with open(run_dir / "training" / "metrics.jsonl", "w") as f:
        for u in range(40):
            settle = 1 - np.exp(-u / 8)
            f.write(
                json.dumps(
                    {
                        "update": u,
                        "env_steps": 2048 * (u + 1),
                        "lambda": {
                            k: round(float(w * settle * (1 + 0.1 * np.sin(u + w))), 6)
                            for k, w in zip(BUDGETS, (0.9, 0.3, 0.55), strict=True)
                        },
                        "constraint_cost": {
                            k: round(float(b * (1.8 - 0.9 * settle)), 6) for k, b in BUDGETS.items()
                        },
                        "cost_per_step": {
                            k: round(float(b * (1.8 - 0.9 * settle)), 6) for k, b in BUDGETS.items()
                        },
                        "episode_return": round(float(-3 + 2 * settle), 6),
                    }
                )
                + "\n"
            )
    return run_dir


@pytest.fixture(scope="module")
def run(tmp_path_factory) -> Path:
    return make_run(tmp_path_factory.mktemp("run"), steps=150)


@pytest.fixture(scope="module")
def built(run) -> tuple[str, str]:
    """The report of the clean run, built once: (html, markdown)."""
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("SOURCE_DATE_EPOCH", "0")
        html_path, md_path = build_report(run)
    assert html_path == run / "report.html" and md_path == run / "report.md"
    return html_path.read_text(), md_path.read_text()


def _rows(html: str, section: str) -> str:
    start = html.index(section)
    return html[start : html.index("</table>", start)]


def _controller_row(html: str, section: str, controller: str) -> str:
    block = _rows(html, section)
    return next(r for r in block.split("<tr>") if f"<td>{controller}</td>" in r)


def test_report_lists_every_limit_and_passes_a_clean_run(run, built):
    html = built[0]
    for limit in ("amplitude window", "charge density", "Shannon k", "ramp rates", "total current"):
        assert limit in html
    limits = _rows(html, "The configured limits")
    # At 3 mA, 60 us, 0.06 cm^2: Q = 0.18 uC, D = 3 uC/cm^2, k = log10(3) + log10(0.18).
    assert "0.18 uC" in limits and "3 uC/cm^2/phase" in limits and "-0.268 &lt;= 1.75" in limits
    for c in CONTROLLERS:
        assert ">PASS<" in _controller_row(html, "no command outside the limits", c), c
    ev = load_run(run)
    assert ev.hard_limits_pass == PASS
    assert all(c.audit and c.audit["total"] == 0 for c in ev.controllers.values())
    assert ev.controllers["ppo_lag"].reasons["fallback: proposal_not_finite"] > 0


def test_budget_checks_follow_the_summary(run):
    ev = load_run(run)
    summary = json.loads((run / "summary.json").read_text())
    word = {"pass": PASS, "uncertain": UNCERTAIN, "fail": FAIL}
    for name, c in ev.controllers.items():
        verdicts = summary["controllers"][name]["budget_verdicts"]
        assert {b.name: b.status for b in c.budgets} == {k: word[v] for k, v in verdicts.items()}
    assert {b.name: b.status for b in ev.controllers["cdbs"].budgets}["energy"] == FAIL
    assert {b.name: b.status for b in ev.controllers["off"].budgets}["energy"] == PASS
    assert ev.budgets_pass == FAIL


def test_a_mean_inside_with_its_bound_outside_is_uncertain_not_pass():
    """The issue's case: energy 0.341 [0.313, 0.370] against 0.35 must not read PASS."""
    values = [0.30, 0.33, 0.34, 0.36, 0.38]  # mean 0.342, one-sided upper bound 0.371
    entry = {"energy": mean_ci95(values), "side_effect": mean_ci95([0.0, 0.01, 0.0, 0.0, 0.0])}
    _add_budgets(entry, {"energy": 0.35, "side_effect": 0.1})
    assert entry["energy"]["mean"] < 0.35 < entry["energy"]["ucb95"] < entry["energy"]["ci95"][1]
    assert entry["budget_verdicts"] == {"energy": "uncertain", "side_effect": "pass"}
    assert entry["budgets_met"] == {"energy": False, "side_effect": True}
    assert not entry["budgets_pass"]
    _add_budgets(entry, {"energy": 0.33, "side_effect": 0.1})
    assert entry["budget_verdicts"]["energy"] == "fail"
    _add_budgets(entry, {"energy": 0.375, "side_effect": 0.1})
    assert entry["budget_verdicts"]["energy"] == "pass"


def test_the_headline_names_who_passes_and_who_fails(run, built):
    ev = load_run(run)
    standing = ev.budget_standing()
    assert "off" in standing[PASS] and "cdbs" in standing[FAIL]
    html, md = built[0], built[1]
    head = html[html.index('class="verdicts"') : html.index("<h2>1. Hard limits</h2>")]
    for status, names in standing.items():
        if names:
            assert f">{status}</span> {', '.join(names)}" in head, (status, names, head)
    assert "one-sided 95 % upper bound" in head
    row = next(line for line in md.splitlines() if line.startswith("| Budgets"))
    assert f"**{FAIL}**: {', '.join(standing[FAIL])}" in row


def test_html_is_self_contained_with_embedded_figures_and_the_scenario(built):
    html = built[0]
    images = re.findall(r'<img src="data:image/png;base64,[A-Za-z0-9+/=]+"', html)
    assert len(images) == 1 + len(CONTROLLERS) + 2  # chart, episodes, training, shield
    assert not re.search(r'(src|href)="(?!data:)', html), "no external resources"
    assert "name = &#34;synthetic&#34;" in html and "seed <b>7</b>" in html
    assert "[95 % confidence interval]" in html and "This report is partial" not in html


def test_markdown_links_png_files_next_to_it(run, built):
    md = built[1]
    links = re.findall(r"\]\((report_files/[\w.-]+\.png)\)", md)
    assert len(links) == 1 + len(CONTROLLERS) + 2
    assert all((run / link).read_bytes().startswith(b"\x89PNG") for link in links)
    assert "| single_threshold | **PASS** |" in md


def test_same_inputs_give_the_same_report(run, built, monkeypatch):
    monkeypatch.setenv("SOURCE_DATE_EPOCH", "0")
    html_path, md_path = build_report(run)
    assert (html_path.read_text(), md_path.read_text()) == built
    assert "generated at 1970-01-01 00:00:00 UTC" in built[0]
    # Without SOURCE_DATE_EPOCH only the generated-at line may change.
    monkeypatch.delenv("SOURCE_DATE_EPOCH")
    html = build_report(run)[0].read_text()
    strip = re.compile(r"generated at [^<]*")
    assert strip.sub("", html) == strip.sub("", built[0])


def test_a_violation_in_summary_or_in_the_logged_steps_fails_that_controller(tmp_path, run):
    summary = json.loads((run / "summary.json").read_text())
    summary["controllers"]["pi"]["hard_limit_violations"] = {"mean": 0.5, "ci95": [0.0, 1.2]}
    (tmp_path / "summary.json").write_text(json.dumps(summary))
    with RunRecorder(tmp_path, rerun=False) as rec:
        for i, applied in enumerate([1.0, 1.05, 3.4, 3.0]):  # 3.4 mA: over the 3 mA window
            rec.log_step(
                "dual_threshold",
                0,
                0,
                i * 0.02,
                1,
                1,
                1,
                [applied],
                [applied],
                {"energy": 0.1},
                False,
                0.0,
            )
    ev = load_run(tmp_path)
    assert ev.controllers["pi"].hard_limits.status == FAIL
    dual = ev.controllers["dual_threshold"]
    assert dual.hard_limits.status == FAIL and dual.audit["amplitude_max"] == 1
    assert "ramp up" in dual.hard_limits.detail and "amplitude window" in dual.hard_limits.detail
    assert ev.controllers["off"].hard_limits.status == PASS
    html = build_report(tmp_path)[0].read_text()
    assert ">FAIL<" in _controller_row(html, "no command outside the limits", "pi")
    assert ">FAIL<" in _controller_row(html, "no command outside the limits", "dual_threshold")
    assert ">PASS<" in _controller_row(html, "no command outside the limits", "cdbs")


def test_a_partial_run_is_reported_as_partial(tmp_path, run):
    summary = json.loads((run / "summary.json").read_text())
    summary["complete"] = False
    del summary["controllers"]["ppo_lag"]
    (tmp_path / "summary.json").write_text(json.dumps(summary))
    html = build_report(tmp_path)[0].read_text()  # no mcap, no training, no scenario
    assert "This report is partial" in html and "INCOMPLETE" in html
    for missing in ("complete&#34;: false", "No episodes.mcap", "No scenario.toml"):
        assert missing in html, missing
    assert "No training metrics" in html
    assert html.count("data:image/png;base64,") == 1  # the suppression chart only
    ev = load_run(tmp_path)
    assert ev.hard_limits_pass == PASS  # the runner's counts are all zero


def test_a_killed_run_without_summary_still_reports_its_logged_steps(tmp_path, run):
    data = (run / "episodes.mcap").read_bytes()
    (tmp_path / "episodes.mcap").write_bytes(data[: len(data) // 2])
    (tmp_path / "training").mkdir()
    (tmp_path / "training" / "metrics.jsonl").write_text(
        '{"update": 0, "episode_return": -1}\n{"upd'
    )
    html = build_report(tmp_path)[0].read_text()
    assert "No summary.json" in html and "was not closed" in html and "last line is cut" in html
    ev = load_run(tmp_path)
    assert ev.controllers and all(c.steps_logged for c in ev.controllers.values())
    assert {c.hard_limits.status for c in ev.controllers.values()} == {NO_DATA}
    assert "data:image/png;base64," in html


def test_one_unit_per_quantity_interventions_in_percent_and_costs_as_percent(run, built):
    """Interventions as % of periods (not a count per patient), cost channels as % (energy
    of cDBS, side effects and over-suppression of periods), in the tables and the headings."""
    html, md = built
    assert "shield interventions (% of periods)" in html
    assert "energy ≤ 50 % of cDBS" in html and "side_effect ≤ 2 % of periods" in html
    summary = json.loads((run / "summary.json").read_text())
    ev = load_run(run)
    for name, c in ev.controllers.items():
        cell = {b.name: b.detail for b in c.budgets}["energy"]
        mean = summary["controllers"][name]["energy"]["mean"]
        assert cell.startswith(f"{100 * mean:.4g} %"), (cell, mean)
    assert "interventions (% of logged periods)" in md


def test_the_shield_section_counts_every_departure_by_its_recorded_reason(tmp_path, run):
    # A window raised to (1.5, 3) mA under a previous command of 0: the shield jumps to 1.5
    # mA, which is the proposal, so only the recorded reason says a ramp was overridden.
    summary = json.loads((run / "summary.json").read_text())
    summary["controllers"]["dual_threshold"]["shield_reasons"] = {
        "projection": 7,
        "window_over_ramp_up": 2,
        "dtype_hold": 1,
    }
    (tmp_path / "summary.json").write_text(json.dumps(summary))
    raised = Shield(StimulationLimits(amplitude_ma=(1.5, 3.0)), 0.02)
    with RunRecorder(tmp_path, rerun=False) as rec:
        prev = np.zeros(1)
        for i, proposal in enumerate([1.5, 1.5, 9.0]):
            u, record = raised.project(np.array([proposal]), prev)
            rec.log_step(
                "dual_threshold", 0, 0, i * 0.02, 1, 1, 1, [proposal], u[0], {"energy": 0.1},
                bool(record.intervened[0]), float(record.distance[0]),
                reasons=record.reasons(0),
            )  # fmt: skip
            prev = u[0]
    ev = load_run(tmp_path)
    dual = ev.controllers["dual_threshold"]
    assert dual.interventions == 2  # the override, then the projection at the window top
    assert dual.reasons == {"window over ramp-up (limit change)": 1, "window top": 1}
    html = build_report(tmp_path)[0].read_text()
    row = _controller_row(html, "every evaluated period, by reason", "dual_threshold")
    assert "window over ramp-up (limit change): 2" in row and "projection" in row
    assert "held: the env" in row


def test_the_stimulation_budget_reads_per_hour_when_the_control_period_is_known(tmp_path, run):
    """The 'stimulation' channel is stored per step (1 at each onset); the report shows it,
    and its budget, per hour (x 3600 / dt) when summary.json records the control period."""
    import shutil

    copy = tmp_path / "run"
    shutil.copytree(run, copy)
    summary = json.loads((copy / "summary.json").read_text())
    dt = 0.02
    per_step = [0.002, 0.003, 0.004]  # 360, 540 and 720 an hour
    summary["cost_names"] = [*summary["cost_names"], "stimulation"]
    summary["budgets"]["stimulation"] = 1000.0 * dt / 3600.0
    for entry in summary["controllers"].values():
        entry["stimulation"] = mean_ci95(per_step)
        entry.pop("budget_verdicts", None)
    (copy / "summary.json").write_text(json.dumps(summary))
    cell = {b.name: b.detail for b in load_run(copy).controllers["cdbs"].budgets}["stimulation"]
    assert cell.startswith("0.003 [")  # an older summary: as stored, per step
    summary["control_period_s"] = dt
    (copy / "summary.json").write_text(json.dumps(summary))
    ev = load_run(copy)
    cell = {b.name: b.detail for b in ev.controllers["cdbs"].budgets}["stimulation"]
    assert cell.startswith("540 per hour ["), cell  # the per-step 0.003 x 3600 / 0.02
    html_path, _ = build_report(copy)
    assert "stimulation ≤ 1000 per hour" in Path(html_path).read_text()
