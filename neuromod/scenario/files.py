"""The shipped scenarios and finding one by name or path."""

from __future__ import annotations

from pathlib import Path

SCENARIO_DIR = Path(__file__).resolve().parents[2] / "scenarios"
"""Where the shipped scenarios live (``scenarios/`` at the repository root)."""


def shipped_scenarios() -> list[Path]:
    """The shipped scenario files, sorted by name."""
    return sorted(SCENARIO_DIR.glob("*.toml"))


def find_scenario(name_or_path: str | Path) -> Path:
    """A scenario path: as given if it exists, else a shipped scenario by name."""
    p = Path(name_or_path)
    if p.exists() or p.suffix == ".toml" or len(p.parts) > 1:
        return p
    shipped = SCENARIO_DIR / f"{p.name}.toml"
    return shipped if shipped.exists() else p
