"""neuromod: safety-constrained closed-loop neuromodulation controllers, in simulation."""

__version__ = "0.1.0"


def _register_envs() -> None:
    """``import neuromod`` registers the gymnasium ids (``gymnasium.register_envs(neuromod)``
    works as for other env packages); without gymnasium there is nothing to register."""
    try:
        import gymnasium  # noqa: F401
    except ModuleNotFoundError:
        return
    from neuromod.envs.registration import register_envs

    register_envs()


_register_envs()
