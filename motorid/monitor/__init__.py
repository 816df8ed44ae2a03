"""Monitoring a working motor against a baseline: ``motorid monitor``'s parts.

- :mod:`~motorid.monitor.regression` — the monitored structure (ARX plus the drive
  direction) and its rows, block by block.
- :mod:`~motorid.monitor.window` — sliding-window IV estimates with their covariance, in
  bounded memory.
- :mod:`~motorid.monitor.physical` — with the current: the physical parameters (R, L, K,
  J, b, Fc, dead zone) of each window and of the baseline, with their covariance.
- :mod:`~motorid.monitor.baseline` — the baseline session fitted in that structure.
- :mod:`~motorid.monitor.drift` — the parameter (χ²) and residual (CUSUM) tests and their
  thresholds from a false-alarm rate.
- :mod:`~motorid.monitor.core` — :class:`Monitor`: blocks in, window reports and events out.
- :mod:`~motorid.monitor.profile` — the operating profile and its dither.
- :mod:`~motorid.monitor.record` — the session in rotating chunks; :mod:`~motorid.monitor.viz`
  — its Rerun recording.

Use::

    from motorid.monitor import Monitor, MonitorSettings, fit_baseline

    monitor = Monitor(fit_baseline("sessions/<id>"), MonitorSettings(window=30.0))
    reports, events = monitor.update(block)   # for each SampleBlock of a continuous run
"""

from motorid.monitor.baseline import Baseline, BaselineError, fit_baseline
from motorid.monitor.core import Monitor, MonitorSettings, WindowReport

__all__ = ["Baseline", "BaselineError", "fit_baseline", "Monitor", "MonitorSettings",
           "WindowReport"]
