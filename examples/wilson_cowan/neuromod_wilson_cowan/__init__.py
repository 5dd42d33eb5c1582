"""An outside package for neuromod: a Wilson-Cowan beta model and a proportional controller.

Installed, its entry points make both usable by name from a scenario (see
``docs/bring_your_own.md`` in neuromod); without installing, by import path
(``"neuromod_wilson_cowan.model:WilsonCowan"``) with this folder on ``PYTHONPATH``.
"""

__version__ = "0.1.0"
