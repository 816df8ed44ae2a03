"""motorid: identify a DC motor's discrete-time model from its own data.

The package is organised one concern per module (see ``docs/`` and the README):
``motor`` (physics), ``signals`` (excitation), ``ident`` (estimators), ``transport``
(sim, serial, CAN), ``protocol`` (wire messages), ``session`` (on-disk sessions),
``viz`` (Rerun), ``cli`` (the ``motorid`` command).
"""

__version__ = "0.1.0"
