"""Checks and loaders more than one command uses: the scenario (with ``--seed``), where a
command may write, a learner checkpoint, a run directory and its files."""

from __future__ import annotations

import os
from pathlib import Path

from neuromod.cli.options import (
    _fail_lines,
    fail,
)


def _load(scenario: str, seed: int | None = None):
    """The scenario (a path, or a shipped scenario's name), with ``--seed`` applied."""
    from neuromod.scenario import ScenarioError, find_scenario, load_scenario

    try:
        s = load_scenario(find_scenario(scenario))
    except ScenarioError as e:
        _fail_lines(e.lines())
    if seed is not None:
        if not 0 <= seed <= 2**31 - 1:
            fail(f"--seed: {seed} is not allowed (allowed: an integer from 0 to {2**31 - 1})")
        s = s.model_copy(update={"seed": seed})
    return s


def _field(scenario: str, path: str) -> str:
    """``FILE: FIELD`` for a field of the scenario named ``scenario``."""
    from neuromod.scenario import find_scenario

    return f"{find_scenario(scenario)}: {path}"


def _writable_dir(path: Path, flag: str | None = "--out") -> Path | None:
    """Fail (one line) unless a run can write to directory ``path``, before anything is
    written; the outermost folder this invocation will create (None: ``path`` exists)."""
    name = f"{flag}: {path}" if flag else f"{path}"
    hint = "" if flag else "; pass --out DIR"
    if path.exists():
        if not path.is_dir():
            fail(f"{name}: exists and is not a directory (allowed: a new or an existing directory)")
        if not os.access(path, os.W_OK | os.X_OK):
            fail(f"{name}: not writable (allowed: a directory you can write to{hint})")
        return None
    first, parent = path, path.parent
    while not parent.exists() and parent != parent.parent:
        first, parent = parent, parent.parent
    if not parent.is_dir():
        fail(f"{name}: cannot be created ({parent} is a file, not a directory)")
    if not os.access(parent, os.W_OK | os.X_OK):
        fail(f"{name}: cannot be created ({parent} is not writable{hint})")
    return first


def _remove_created(created: Path | None, run_dir: Path) -> None:
    """After a user error: remove the folders this invocation created, unless training left
    a checkpoint in them (never a folder that existed before)."""
    if created is not None and not any((run_dir / "training").glob("*.pt")):
        import shutil

        shutil.rmtree(created, ignore_errors=True)


CHECKPOINT_ALLOWED = (
    "allowed: a checkpoint written by `neuromod train`, e.g. RUN_DIR/training/checkpoint.pt"
)


def _check_checkpoint(path: Path, s, field: str) -> None:
    """Fail (one line naming ``field`` and the file) unless ``path`` is a checkpoint whose
    policy fits scenario ``s``'s task; before anything is written."""
    name = "checkpoint.pt"
    if not path.exists():
        fail(f"{field}: {path}: no such file")
    if path.is_dir():
        if (path / "training" / name).is_file():
            fail(
                f"{field}: {path}: a run directory, not a checkpoint (allowed: a checkpoint "
                f"file, here {path / 'training' / name})"
            )
        if not (path / name).is_file():
            fail(f"{field}: {path}: a directory without {name} ({CHECKPOINT_ALLOWED})")
    elif path.stat().st_size == 0:
        fail(f"{field}: {path}: an empty file, not a checkpoint ({CHECKPOINT_ALLOWED})")
    from neuromod.controllers import LearnerMissingError, load_learned

    try:
        ctrl = load_learned(path)  # rebuilds the policy: everything evaluation reads is there
        from neuromod.learn.checkpoint import load_checkpoint

        state = load_checkpoint(path)
    except LearnerMissingError as e:
        fail(str(e))
    except OSError as e:
        fail(f"{field}: {path}: cannot be read ({e.strerror})")
    except KeyError as e:
        fail(f"{field}: {path}: not a checkpoint (no {e} in it) ({CHECKPOINT_ALLOWED})")
    except (ValueError, TypeError, RuntimeError, AttributeError) as e:
        # CheckpointError (a ValueError) names the file and why; the rest: a file torch
        # reads that holds something other than a policy.
        text = str(e).splitlines()[0] if str(e) else type(e).__name__
        text = text if text.startswith(str(path)) else f"{path}: not a checkpoint ({text})"
        fail(f"{field}: {text} ({CHECKPOINT_ALLOWED})")
    trained = [str(c) for c in state.get("cost_names") or []]
    channels = list(s.budget_map())
    if trained and not set(trained) <= set(channels):

        def task(costs: list[str]) -> str:
            kind = "a walker task" if "velocity" in costs else "a neuromodulation task"
            return f"{kind} (costs {', '.join(costs)})"

        fail(
            f"{field}: {path}: trained for {task(trained)}, but scenario {s.name!r} is "
            f"{task(channels)} (allowed: a checkpoint trained for this scenario's task)"
        )
    obs, act = int(state["actor_spec"]["obs_dim"]), int(ctrl.n_channels)
    want_obs, want_act = _task_dims(s)
    if (want_obs is not None and want_obs != obs) or (want_act is not None and want_act != act):

        def n(k: int | None, what: str) -> str:
            return f"{k} {what}" if k == 1 else f"{k} {what}s"

        has = n(want_act, "action") if want_obs is None else f"{want_obs} and {want_act}"
        fail(
            f"{field}: {path}: its policy takes {n(obs, 'observation')} and gives "
            f"{n(act, 'action')}, but scenario {s.name!r} ({s.env_id}) has {has} (allowed: a "
            "checkpoint trained for this scenario's task)"
        )


def _task_dims(s) -> tuple[int | None, int | None]:
    """(observations, actions) of the scenario's task, None where not known without
    building its patients: a neuromodulation task's observation follows its channels, so
    only those are compared; a walker whose env cannot be built here gives (None, None)
    (the run says why)."""
    if not s.is_walker:
        return None, s.stimulation_limits().n_channels
    import warnings

    import gymnasium as gym

    from neuromod.runner import make_env

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            env = make_env(s, "eval", num_envs=1)
    except (ImportError, OSError, gym.error.Error):
        return None, None
    try:
        return int(env.single_observation_space.shape[0]), int(env.single_action_space.shape[0])
    finally:
        env.close()


def _run_dir(path: Path) -> Path:
    if not path.exists():
        fail(f"{path}: no such run directory")
    if not path.is_dir():
        fail(f"{path}: not a directory (allowed: a run directory)")
    return path


def _check_run_files(run_dir: Path) -> None:
    """Fail (one line naming the file) where a file of the run is not what the run wrote:
    the runner writes summary.json atomically, so a damaged one was not left by a run. An
    episodes.mcap cut short (a killed run) is fine: the report reads it up to its end."""
    import json

    summary = run_dir / "summary.json"
    if summary.exists():
        try:
            data = json.loads(summary.read_text(encoding="utf-8"))
        except (OSError, ValueError) as e:  # UnicodeDecodeError and JSONDecodeError included
            why = getattr(e, "strerror", None) or str(e).splitlines()[0]
            fail(
                f"{summary}: not a run summary ({why}) (allowed: the summary.json a run "
                "writes; move it away to report from the rest)"
            )
        if not isinstance(data, dict):
            fail(
                f"{summary}: not a run summary (a JSON {type(data).__name__}, not an object) "
                "(allowed: the summary.json a run writes; move it away to report from the rest)"
            )
    scenario = run_dir / "scenario.toml"
    if scenario.exists():
        try:
            scenario.read_text(encoding="utf-8")
        except UnicodeDecodeError:
            fail(f"{scenario}: not a UTF-8 text file (allowed: the scenario.toml a run writes)")
        except OSError as e:
            fail(f"{scenario}: cannot be read ({e.strerror})")
    _check_magic(run_dir / "episodes.mcap", b"\x89MCAP", "an MCAP recording")


def _check_magic(path: Path, magic: bytes, what: str) -> None:
    """Fail unless ``path`` (where it exists and is not empty) starts like ``what``."""
    if not path.exists():
        return
    if path.is_dir():
        fail(f"{path}: is a directory (allowed: {what} a run writes)")
    try:
        with path.open("rb") as f:
            head = f.read(len(magic))
    except OSError as e:
        fail(f"{path}: cannot be read ({e.strerror})")
    if head and head != magic:
        fail(f"{path}: not {what} (it does not start like one; allowed: {what} a run writes)")
