"""Figure helpers."""

import numpy as np

from rigsim.figures import envelope


def test_envelope_keeps_every_runs_extremes_in_time_order():
    rng = np.random.default_rng(1)
    t = np.arange(90_001) * 1e-3
    y = np.sin(t) + rng.normal(0, 0.1, len(t))
    y[12_345] = 9.0  # a one-sample spike must survive
    te, ye = envelope(t, y, bins=2000)
    assert len(te) <= 2 * 2000 + 45 and np.all(np.diff(te) > 0)
    assert ye.max() == 9.0 and ye.min() == y.min()
    m = len(t) // 2000
    for k in (0, 777, 1999):  # each run's min and max are kept
        run = y[k * m:(k + 1) * m]
        kept = ye[(te >= t[k * m]) & (te <= t[(k + 1) * m - 1])]
        assert run.min() in kept and run.max() in kept
    short = np.arange(5000.0)
    assert envelope(short, short)[1] is short  # short series pass unchanged
