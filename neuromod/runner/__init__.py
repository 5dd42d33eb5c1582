"""The scenario runner: train where there is a learner, evaluate every controller on held-out
patients, log, summarise and report. ``neuromod run`` calls :func:`run`.

A run directory (``docs/outputs.md``)::

    scenario.toml       the resolved scenario (every default written out)
    training/           the learner's checkpoints and metrics.jsonl
    episodes.mcap       per-episode summaries, training updates, steps of the logged patients
    episodes.rrd        the same for the Rerun viewer
    summary.json        the numbers (rewritten after each controller: "complete" says if done)
    report.html/.md     the report (neuromod.report)

Evaluation. Every controller meets the same held-out patients (drawn with
``seed + HELD_OUT_SEED_OFFSET``, never the training seed) with the same noise: episode ``e``
starts with ``reset(seed=EVAL_SEED_BASE + e)`` for each controller, so paired comparisons
share their random numbers. Each proposal passes the env's shield; the applied commands are
audited independently with :func:`safety.audit.count_violations`.

Metrics (per patient, averaged over its evaluation episodes; then mean and 95 % interval
across patients):

- ``biomarker_pct_of_off``: 100 x mean true biomarker / its mean with stimulation off, same
  patient and noise (the "off" controller is always run as the reference).
- ``biomarker_pct_of_calibration``: 100 x mean ``biomarker_norm`` (relative to the untreated
  level the calibration recorded, which sits below the steady untreated level).
- ``symptom_pct_of_off``: the same as the first, for the model's symptom proxy.
- ``teed_pct_of_cdbs``: 100 x mean TEED / TEED of constant cDBS at ``baselines.cdbs``'s
  amplitude (so cDBS itself reads a little under 100 % while it ramps up at the start).
- ``stimulation_time_pct``: % of periods in which stimulation is on, i.e. some channel's
  applied amplitude is above ``STIM_ON_FRACTION`` (10 %) of the cDBS amplitude: the
  "stimulation time" of the clinical aDBS papers (Little et al. 2013 report adaptive DBS
  on for about half the time of continuous DBS). cDBS itself reads ~100 %.
- ``time_in_window_pct``: % of periods with biomarker / (its mean off) inside
  ``objective.therapeutic_window``.
- one entry per cost channel (its per-step mean), ``side_effect_rate_pct``,
  ``shield_interventions`` (per patient, count), ``shield_mean_distance_ma`` (over the
  intervened periods), ``shield_fallbacks``, ``hard_limit_violations`` (the audit, per patient),
  ``reward``.

Interval: Student-t, mean +- t(0.975, n - 1) s / sqrt(n) over the n held-out patients (each
patient's value is one sample); with one patient the interval is the point.

The package, bottom to top (each module imports only those before it):

- ``base``: the constants, :class:`RunError`, :class:`Progress` and :class:`QuietProgress`.
- ``build``: the envs (:func:`make_env`, :func:`env_kwargs`), controller parameters, the
  learner's config.
- ``metrics``: the per-patient sums (:class:`Accumulator`) and :class:`Evaluation`; the statistics
  themselves are :mod:`neuromod.stats`.
- ``audit``: the independent audit of the applied commands.
- ``outputs``: the run directory (:class:`Run`, ``summary.json``), recorder, report, versions.
- ``evaluate`` and ``walker``: :class:`NeuromodEvaluator` and :class:`WalkerEvaluator`.
- ``train``: :func:`train_learner`.
- ``pipeline``: :func:`run` and :func:`train_only`, the steps of a run top to bottom.
"""

from __future__ import annotations

from neuromod.controllers import LEARNED, Controller, load_learned, make_controller
from neuromod.runner.audit import _audit_rows as _audit_rows
from neuromod.runner.audit import _box_violations as _box_violations
from neuromod.runner.base import (
    EVAL_SEED_BASE,
    REFERENCE,
    STIM_ON_FRACTION,
    SUMMARY_SCHEMA,
    Progress,
    QuietProgress,
    RunError,
)
from neuromod.runner.build import _apply_estimator as _apply_estimator
from neuromod.runner.build import (
    apply_estimator_settings,
    controller_params,
    env_kwargs,
    learner_config,
    make_env,
    stimulation_on_ma,
)
from neuromod.runner.evaluate import NeuromodEvaluator
from neuromod.runner.evaluate import _fallback_name as _fallback_name
from neuromod.runner.metrics import Accumulator, Evaluation
from neuromod.runner.metrics import _Acc as _Acc
from neuromod.runner.metrics import _json_float as _json_float
from neuromod.runner.metrics import _pct as _pct
from neuromod.runner.outputs import (
    NullRecorder,
    Run,
    build_report,
    default_run_dir,
    machine,
    open_recorder,
    patient_model_origin,
    plugin_origins,
    versions,
    write_json,
)
from neuromod.runner.outputs import _clean as _clean
from neuromod.runner.pipeline import RunResult, run, train_only
from neuromod.runner.pipeline import _evaluate_all as _evaluate_all
from neuromod.runner.pipeline import _torch_threads as _torch_threads
from neuromod.runner.train import TrainOutcome, train_learner
from neuromod.runner.train import _training_summary as _training_summary
from neuromod.runner.walker import WalkerEvaluator
from neuromod.runner.walker import _find_shield as _find_shield
from neuromod.scenario import Scenario
from neuromod.stats import BUDGET_FAIL, BUDGET_PASS, BUDGET_UNCERTAIN, budget_verdict, mean_ci95
from neuromod.stats import _add_budgets as _add_budgets
from safety.wrappers import INPUT_REASONS

__all__ = [
    "BUDGET_FAIL",
    "BUDGET_PASS",
    "BUDGET_UNCERTAIN",
    "EVAL_SEED_BASE",
    "INPUT_REASONS",
    "LEARNED",
    "REFERENCE",
    "STIM_ON_FRACTION",
    "SUMMARY_SCHEMA",
    "Controller",
    "Accumulator",
    "Evaluation",
    "NeuromodEvaluator",
    "NullRecorder",
    "Progress",
    "QuietProgress",
    "Run",
    "RunError",
    "RunResult",
    "Scenario",
    "TrainOutcome",
    "WalkerEvaluator",
    "apply_estimator_settings",
    "budget_verdict",
    "build_report",
    "controller_params",
    "default_run_dir",
    "env_kwargs",
    "learner_config",
    "load_learned",
    "machine",
    "make_controller",
    "make_env",
    "mean_ci95",
    "open_recorder",
    "patient_model_origin",
    "plugin_origins",
    "run",
    "stimulation_on_ma",
    "train_learner",
    "train_only",
    "versions",
    "write_json",
]
