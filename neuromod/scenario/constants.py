"""The names and defaults the scenario schema shares (models, ids, budgets)."""

from __future__ import annotations

NEUROMOD_MODELS = ("pavlides", "kuramoto", "epileptor", "linear")
WALKER_MODELS = ("walker2d", "ant", "bipedal_walker", "walker2d_v4", "ant_v4")
ENV_IDS: dict[str, str] = {
    "pavlides": "neuromod/ParkinsonBeta-v0",
    "kuramoto": "neuromod/KuramotoSync-v0",
    "epileptor": "neuromod/EpilepsyRNS-v0",
    "linear": "neuromod/LinearBiomarker-v0",
    "walker2d": "neuromod/SafeWalker2dVelocity-v0",
    "ant": "neuromod/SafeAntVelocity-v0",
    "bipedal_walker": "neuromod/SafeBipedalWalker-v0",
    "walker2d_v4": "neuromod/SafeWalker2dVelocity-v1",
    "ant_v4": "neuromod/SafeAntVelocity-v1",
}
"""The gymnasium id each built-in ``patients.model`` runs on."""
GENERIC_ENV_ID = "neuromod/Patient-v0"
"""The env id for any patient model, built-in or outside (``model=`` names it)."""

HELD_OUT_SEED_OFFSET = 1_000_000
"""Held-out patients are drawn with seed ``seed + HELD_OUT_SEED_OFFSET`` (training: ``seed``);
patient ``k`` of seed ``s`` comes from ``default_rng([s, k])``, so the two cohorts differ."""

BASELINE_NAMES = ("off", "cdbs", "single_threshold", "dual_threshold", "pi", "responsive")
STIMULATION_CHANNEL = "stimulation"
"""The cost channel a ``budgets.stimulations_per_hour`` adds (``neuromod.loop``)."""
DETECTOR_BASELINES = ("responsive",)
"""Baselines that act on the seizure detector's flag: only with a ``[detector]``, and then
compared by default."""
LEARNED = "learned"
NEUROMOD_BUDGETS = {"energy": 0.5, "side_effect": 0.02, "over_suppression": 0.05}
"""Default budgets (per-step averages) of the neuromodulation cost channels."""
NEUROMOD_SECTIONS = (
    "sensor",
    "estimator",
    "detector",
    "limits",
    "objective",
    "baselines",
    "programming",
)
"""The sections that apply to neuromodulation only (a walker task refuses them)."""
WALKER_BUDGETS = {"velocity": 25.0}
"""Default budget of the walker cost channel (per episode; Safety-Gymnasium's limit)."""
