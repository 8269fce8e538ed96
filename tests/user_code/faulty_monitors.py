"""User monitors that misbehave, for the tests of the error barrier around user code."""

from rigsim.simulation.controller import PythonController


class RaisesMidRun(PythonController):
    """Raises at ``at`` seconds of simulated time."""

    name = "raises_mid_run"

    def __init__(self, ctx, settings):
        self.at = float(settings.get("at", 0.5))

    def correct(self, inputs, ema_inputs, u, c):
        if inputs.time_s >= self.at:
            raise ZeroDivisionError("a bug in the user's monitor")


def raising_factory(ctx, settings):
    if settings.get("fail"):
        raise KeyError("a bug in the user's factory")
    return RaisesMidRun(ctx, settings)


class Corrects(PythonController):
    """A "monitor" that writes corrections: the rig loop discards them."""

    name = "corrects"

    def __init__(self, ctx, settings):
        pass

    def correct(self, inputs, ema_inputs, u, c):
        c[0] += 1e-3
        if u.shape[0]:
            u[0] += 1e-3

    def update(self, inputs, ema_inputs, u, c):
        c[0] += 1e-3


def corrects_factory(ctx, settings):
    return Corrects(ctx, settings)
