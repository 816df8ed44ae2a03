"""Speed control from an identified model: design, prediction, validation on the device.

``motorid tune`` designs a PI speed controller for the device's integer loop
(:mod:`motorid.speed_loop`) from a session's model; ``motorid run --closed-loop`` runs it
and sets the measured response against the prediction. The modules, bottom to top:

- :mod:`~motorid.control.plant`: the model and the device's scales (period, supply, PWM,
  encoder, voltage limit) in one object.
- :mod:`~motorid.control.design`: PI gains by loop shaping (crossover and phase margin) or
  pole placement (settling time and overshoot), on the discrete model with its input delay;
  the integer gains; Ziegler–Nichols for comparison.
- :mod:`~motorid.control.predict`: the closed loop simulated sample by sample with the
  device's integer arithmetic (clamping anti-windup, duty limit, encoder quantisation), and
  the step metrics.
- :mod:`~motorid.control.margins`: gain, phase and delay margins and the peak sensitivity.
- :mod:`~motorid.control.robustness`: the predicted overshoot over draws from the model's
  covariance.
- :mod:`~motorid.control.controller`: ``controller.json``, and the check that it fits the
  device it is run on.
- :mod:`~motorid.control.closed_loop_fit`: identification from closed-loop data with the
  known controller (the joint input–output approach with the setpoint as instrument).
- :mod:`~motorid.control.validation`: the run's sink: measured against predicted,
  ``closed_loop.json``, its report section and the Rerun overlay.
"""

from motorid.control.controller import Controller, ControllerMismatch, load_controller
from motorid.control.design import (
    DesignError,
    PIDesign,
    design_loop_shaping,
    design_pole_placement,
    ziegler_nichols,
)
from motorid.control.plant import Plant
from motorid.control.predict import StepMetrics, simulate_closed_loop, step_metrics

__all__ = ["Plant", "PIDesign", "DesignError", "design_loop_shaping",
           "design_pole_placement", "ziegler_nichols", "simulate_closed_loop", "step_metrics",
           "StepMetrics", "Controller", "ControllerMismatch", "load_controller"]
