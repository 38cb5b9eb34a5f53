"""The ray distributions of the C tools, tests and benchmarks
(client/rays/rays.c), the same rays bit for bit under the same names:
splitmix64 draws, float32 arithmetic in the C code's order, cos and sin
rounded once from double."""

from __future__ import annotations

from typing import Tuple

import numpy as np

#: The distributions, in client/rays/rays.h's order.
DISTRIBUTIONS = ("uniform", "camera", "hemisphere", "directional",
                 "clustered", "pixels")
_DRAWS = {"uniform": 5, "camera": 2, "pixels": 2, "hemisphere": 6,
          "directional": 3, "clustered": 7}  # splitmix64 draws a ray

M64 = np.uint64(0xFFFFFFFFFFFFFFFF)
GOLDEN = np.uint64(0x9E3779B97F4A7C15)


def _splitmix(state0, k):
    """The first k outputs of splitmix64 from state0 (client/rays/rays.c):
    the state only steps by a constant, so every draw is computed at once."""
    with np.errstate(over="ignore"):
        s = np.uint64(state0) + GOLDEN * np.arange(1, k + 1, dtype=np.uint64)
        z = (s ^ (s >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
        z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
        return z ^ (z >> np.uint64(31))


def _unit(z):
    """rt_rng_float: 24 bits as a float32 in [0, 1)."""
    return (z >> np.uint64(40)).astype(np.float32) * np.float32(1.0 / 16777216.0)


def _trig(phi):
    """cos and sin of float32 angles, each rounded once from double."""
    p = phi.astype(np.float64)
    return np.cos(p).astype(np.float32), np.sin(p).astype(np.float32)


def _sphere(u_z, u_phi):
    f = np.float32
    z = f(2.0) * u_z - f(1.0)
    phi = f(6.2831853) * u_phi
    r = np.sqrt(np.maximum(f(0.0), f(1.0) - z * z))
    c, s = _trig(phi)
    return np.stack([r * c, r * s, z], axis=1)


def generate(name: str, n: int,
             seed: int = 1) -> Tuple[np.ndarray, np.ndarray]:
    """n rays of the named distribution from seed: (origins, directions),
    float32 (n, 3) each, the same as rt_rays_generate's."""
    if name not in _DRAWS:
        raise ValueError(f"unknown distribution {name!r}: choose one of "
                         f"{', '.join(DISTRIBUTIONS)}")
    f = np.float32
    with np.errstate(over="ignore"):
        s0 = np.uint64(seed) * np.uint64(0x2545F4914F6CDD1D) + np.uint64(1)
    per = _DRAWS[name]
    pre = 8 * 5 + 2  # the clusters' origins and directions, the light
    z = _splitmix(s0, pre + per * n)
    head, draws = z[:pre], z[pre:].reshape(n, per)
    hu = _unit(head)
    cl = hu[:40].reshape(8, 5)
    cluster_o = f(20.0) * cl[:, :3] - f(10.0)
    cluster_d = _sphere(cl[:, 3], cl[:, 4])
    light = _sphere(hu[40:41], hu[41:42])[0]
    u = _unit(draws)
    o = np.zeros((n, 3), np.float32)
    d = np.zeros((n, 3), np.float32)
    if name == "uniform":
        o = f(2.0) * u[:, :3] - f(1.0)
        d = _sphere(u[:, 3], u[:, 4])
    elif name in ("camera", "pixels"):
        o[:] = (0.5, 1.5, -4.0)
        if name == "camera":
            x = f(2.0) * u[:, 0] - f(1.0)
            y = f(2.0) * u[:, 1] - f(1.0)
        else:
            w = 1
            while w * w < n:
                w += 1
            h = (n + w - 1) // w
            i = np.arange(n)
            x = f(2.0) * ((i % w).astype(f) + u[:, 0]) / f(w) - f(1.0)
            y = f(2.0) * ((i // w).astype(f) + u[:, 1]) / f(h) - f(1.0)
        d = np.stack([f(0.6) * x, f(0.45) * y, np.ones(n, f)], axis=1)
    elif name == "hemisphere":
        face = (draws[:, 0] % np.uint64(6)).astype(np.int64)
        axis = face // 2
        sign = np.where(face & 1, f(1.0), f(-1.0))
        o = f(2.0) * u[:, 1:4] - f(1.0)
        rows = np.arange(n)
        o[rows, axis] = sign
        u1, u2 = u[:, 4], u[:, 5]
        rr = np.sqrt(u1)
        c, s = _trig(f(6.2831853) * u2)
        nz = np.sqrt(np.maximum(f(0.0), f(1.0) - u1))
        d[rows, axis] = sign * nz
        d[rows, (axis + 1) % 3] = rr * c
        d[rows, (axis + 2) % 3] = rr * s
    elif name == "directional":
        o = f(10.0) * u - f(5.0)
        d[:] = light
    elif name == "clustered":
        c = (draws[:, 0] % np.uint64(8)).astype(np.int64)
        o = cluster_o[c] + f(0.01) * (u[:, 1:7:2] - f(0.5))
        d = cluster_d[c] + f(0.02) * (u[:, 2:7:2] - f(0.5))
    return np.ascontiguousarray(o, np.float32), np.ascontiguousarray(d, np.float32)
