"""``python -m neuromod.cli``: the `neuromod` command line."""

from neuromod.cli import app

if __name__ == "__main__":  # pragma: no cover
    app()
