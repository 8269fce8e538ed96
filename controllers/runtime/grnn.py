"""General regression neural network (Fig. 5-6): a static map from the rig's operating point to Δx*.

One neuron per combination of the per-input centres (7 x 7 = 49 for the paper's force and stroke).
With u the normalised input and c_i the neuron positions, the activation is Gaussian in the squared
Euclidean distance ξ_i = |u - c_i|², A_i = exp(-ξ_i / (2 σ²)), and the output is the normalised sum
y = Σ Θ_i A_i / Σ A_i (linear in the weights Θ: y = Θᵀ Â, Â = A / Σ A).

Normalisation: each input is divided by its known range, u = q/q_max in [-1, 1]. The force input is
then warped, u = sign(q)·|q/q_max|^(1/p) with p = ``force_centre_exponent``, and the centres are evenly
spaced in u: in newtons they sit at F_max·sign(s)|s|^p (p = 2: 0, ±F_max/9, ±4F_max/9, ±F_max), close
together around F = 0 where backlash makes the mismatch steep, and the Euclidean distance measured in u
makes the neurons there narrow in newtons. σ is given as a fraction of the centre spacing in u.

Weights are saved as plain JSON (never pickle): inputs, ranges, centres, σ and the weights, so a
trained network can start the next run (``controllers.grnn.initial_weights``).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from rigsim.base.jit import kernel

FORMAT = "rigsim-grnn-1"


@dataclass(frozen=True)
class GrnnInput:
    name: str          # "force" [N], "stroke" [m], "speed" [m/s]
    range: float       # |q| <= range maps to [-1, 1]; beyond it the input is clipped
    exponent: float = 1.0  # centre warp p (1: even spacing)

    def normalise(self, q):
        u = np.clip(np.asarray(q, float) / self.range, -1.0, 1.0)
        return u if self.exponent == 1.0 else np.sign(u) * np.abs(u) ** (1.0 / self.exponent)

    def centres_physical(self, n: int) -> np.ndarray:
        s = np.linspace(-1.0, 1.0, n)
        return self.range * np.sign(s) * np.abs(s) ** self.exponent


@kernel
def activations_into(q, ranges, exponents, grid, inv2s2, scratch, out):
    """Â for one operating point q (physical inputs) into ``out``.

    The Gaussian of a squared Euclidean distance factorises over the inputs, and so does its
    normalisation, so Â is the Kronecker product of per-input normalised vectors: d exponentials
    of n_centres each, not n^d. ``scratch`` is a (d, n_centres) work array.
    """
    d, n = scratch.shape
    for k in range(d):
        v = q[k] / ranges[k]
        v = 1.0 if v > 1.0 else (-1.0 if v < -1.0 else v)
        if exponents[k] != 1.0:
            v = math.copysign(abs(v) ** (1.0 / exponents[k]), v)
        s = 0.0
        for i in range(n):
            x = grid[i] - v
            a = math.exp(x * x * -inv2s2)
            scratch[k, i] = a
            s += a
        for i in range(n):
            scratch[k, i] /= s
    size = n
    for i in range(n):
        out[i] = scratch[0, i]
    for k in range(1, d):  # out <- kron(out, A_k), in place from the back
        for idx in range(size - 1, -1, -1):
            base = out[idx]
            for j in range(n - 1, -1, -1):
                out[idx * n + j] = base * scratch[k, j]
        size *= n


class Grnn:
    """The network: :meth:`activations` (normalised Â), :meth:`output`, weights ``theta`` [m]."""

    def __init__(self, inputs: list[GrnnInput], centres_per_input: int = 7, width: float = 0.6,
                 theta: np.ndarray | None = None):
        if centres_per_input < 2:
            raise ValueError("centres_per_input must be >= 2")
        self.inputs = list(inputs)
        self.n_centres = centres_per_input
        self.width = width
        grid = np.linspace(-1.0, 1.0, centres_per_input)
        mesh = np.meshgrid(*([grid] * len(self.inputs)), indexing="ij")
        self.centres = np.stack([m.ravel() for m in mesh], axis=1)  # (N, d), normalised coordinates
        self.grid = grid
        self.ranges = np.array([i.range for i in self.inputs], float)
        self.exponents = np.array([i.exponent for i in self.inputs], float)
        self.scratch = np.zeros((len(self.inputs), centres_per_input))  # work array of activations_into
        self.sigma = width * (grid[1] - grid[0])
        self.inv_2sigma2 = 1.0 / (2.0 * self.sigma ** 2)
        n = len(self.centres)
        self.theta = np.zeros(n) if theta is None else np.asarray(theta, float).copy()
        if self.theta.shape != (n,):
            raise ValueError(f"weights: expected {n} values, got {self.theta.shape}")

    @property
    def n_neurons(self) -> int:
        return len(self.centres)

    def normalise(self, q: np.ndarray) -> np.ndarray:
        """Physical inputs (..., d) -> normalised (..., d)."""
        q = np.asarray(q, float)
        return np.stack([inp.normalise(q[..., k]) for k, inp in enumerate(self.inputs)], axis=-1)

    def activations(self, q: np.ndarray) -> np.ndarray:
        """Normalised activations Â (..., N) for physical inputs q (..., d)."""
        u = self.normalise(q)
        xi = np.sum((u[..., None, :] - self.centres) ** 2, axis=-1)
        a = np.exp(-(xi - xi.min(axis=-1, keepdims=True)) * self.inv_2sigma2)  # shifted: no underflow of Σ A
        return a / a.sum(axis=-1, keepdims=True)

    def activations_one(self, q) -> np.ndarray:
        """Â for one operating point, fast (the hot path at the rig rate; see :func:`activations_into`)."""
        out = np.empty(self.n_neurons)
        activations_into(np.asarray(q, float), self.ranges, self.exponents, self.grid, self.inv_2sigma2,
                         self.scratch, out)
        return out

    def output(self, q: np.ndarray, theta: np.ndarray | None = None) -> np.ndarray:
        th = self.theta if theta is None else theta
        return self.activations(q) @ th

    def centres_physical(self) -> list[np.ndarray]:
        return [inp.centres_physical(self.n_centres) for inp in self.inputs]

    # --- plain-format persistence
    def to_dict(self) -> dict:
        return {"format": FORMAT, "centres_per_input": self.n_centres, "width": self.width,
                "inputs": [{"name": i.name, "range": i.range, "exponent": i.exponent} for i in self.inputs],
                "centres_physical": [c.tolist() for c in self.centres_physical()],
                "weights_m": self.theta.tolist()}

    def save(self, path: str | Path) -> None:
        Path(path).write_text(json.dumps(self.to_dict(), indent=1) + "\n")

    @classmethod
    def load(cls, path: str | Path) -> "Grnn":
        data = json.loads(Path(path).read_text())
        if data.get("format") != FORMAT:
            raise ValueError(f"{path}: not a {FORMAT} weights file")
        inputs = [GrnnInput(i["name"], float(i["range"]), float(i.get("exponent", 1.0))) for i in data["inputs"]]
        return cls(inputs, int(data["centres_per_input"]), float(data["width"]), np.asarray(data["weights_m"]))

    def compatible(self, other: "Grnn") -> bool:
        return (self.n_centres == other.n_centres and math.isclose(self.width, other.width)
                and [(i.name, i.range, i.exponent) for i in self.inputs]
                == [(i.name, i.range, i.exponent) for i in other.inputs])
