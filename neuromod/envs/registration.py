"""Registers every neuromod environment id with gymnasium (idempotent)."""

from __future__ import annotations

NEUROMOD_IDS = (
    "neuromod/ParkinsonBeta-v0",
    "neuromod/KuramotoSync-v0",
    "neuromod/EpilepsyRNS-v0",
    "neuromod/LinearBiomarker-v0",
)
WALKER_IDS = (
    "neuromod/SafeWalker2dVelocity-v0",
    "neuromod/SafeAntVelocity-v0",
    "neuromod/SafeBipedalWalker-v0",
)


GENERIC_ID = "neuromod/Patient-v0"
"""Any patient model, built-in or outside: ``gymnasium.make("neuromod/Patient-v0",
model="my_models.wilson_cowan:WilsonCowan")`` (or a registered or entry-point name)."""

NEUROMOD_TASKS: dict[str, dict] = {
    "neuromod/ParkinsonBeta-v0": {"model": "pavlides"},
    "neuromod/KuramotoSync-v0": {"model": "kuramoto"},
    "neuromod/EpilepsyRNS-v0": {
        "model": "epileptor",
        "scoring": {"energy_weight": 0.05, "over_suppression_floor": 0.0},
    },
    "neuromod/LinearBiomarker-v0": {"model": "linear"},
    GENERIC_ID: {},
}
"""Each neuromodulation id's keyword arguments, as plain data (registering imports nothing
heavier than gymnasium, so ``import neuromod`` registers every id cheaply)."""


def register_envs() -> None:
    """Register the ids that are not registered yet (idempotent)."""
    import gymnasium as gym

    from neuromod.envs.walkers import register_walkers

    for env_id, kw in NEUROMOD_TASKS.items():
        if env_id in gym.registry:
            continue
        entry = "make_patient" if env_id == GENERIC_ID else "make_neuromod"
        gym.register(
            id=env_id,
            entry_point=f"neuromod.envs.neuromod_env:{entry}",
            vector_entry_point=f"neuromod.envs.neuromod_env:{entry}_vec",
            kwargs=dict(kw),
            disable_env_checker=True,
        )
    register_walkers()
