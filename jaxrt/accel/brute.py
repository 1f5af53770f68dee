"""Brute force: every ray against every primitive. The oracle every other structure is tested against."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from jaxrt.accel.primitives import AbstractAccel, Counters, Hit, PrimitiveRows, intersect_row, primitive_counts, ray_constants
from jaxrt.shapes import PrimitiveKinds


class BruteForce(AbstractAccel, strict=True):
    """Tests primitives in chunks of `chunk` rows (padding rows never hit)."""

    rows: jax.Array  # (n_chunks, chunk, 9 or 18)
    ids: jax.Array  # (n_chunks, chunk) global ids, -1 for padding
    kinds: PrimitiveKinds
    n_primitives: jax.Array

    def _tests(self, rc, rows, ids, t_max):
        """(hit, t) of the ray against every row of a chunk; padding rows never hit."""
        hit, t = jax.vmap(lambda row, gid: intersect_row(rc, row, gid, t_max, self.kinds))(rows, ids)
        return hit & (ids >= 0), t

    def _chunk(self, rc, rows, ids, t_max):
        hit, t = self._tests(rc, rows, ids, t_max)
        # the distances computed once (behind the barrier XLA:CPU fused the tests into both reductions)
        t = jax.lax.optimization_barrier(jnp.where(hit, t, jnp.inf))
        t_min = jnp.min(t)
        # min then min over matching indices: cheaper than argmin on XLA:CPU; ties pick the lowest id.
        big = jnp.iinfo(jnp.int32).max
        best = jnp.min(jnp.where((t == t_min) & (t < jnp.inf), ids, big))  # a hit is a finite t
        return t_min, jnp.where(best == big, -1, best)

    def closest_hit_counted(self, o, d, t_max, time=0.0):
        rc = ray_constants(o, d, time)

        def step(carry, chunk):
            t_best, prim = carry
            t, p = self._chunk(rc, chunk[0], chunk[1], jnp.minimum(t_max, t_best))
            better = t < t_best
            return (jnp.where(better, t, t_best), jnp.where(better, p, prim)), None

        init = (jnp.asarray(jnp.inf, jnp.float32), jnp.asarray(-1, jnp.int32))
        (t, prim), _ = jax.lax.scan(step, init, (self.rows, self.ids))
        return Hit(t, prim), Counters(jnp.int32(self.rows.shape[0]), jnp.int32(0), self.n_primitives)

    def any_hit(self, o, d, t_max, time=0.0):
        rc = ray_constants(o, d, time)
        n_chunks = self.rows.shape[0]

        def blocked(rows, ids):  # any hit closer than t_max: no closest one, no id
            hit, t = self._tests(rc, rows, ids, t_max)
            return jnp.any(hit & (t < t_max))

        if n_chunks == 1:  # no loop: a while_loop of one trip still costs its condition's kernels per call
            return blocked(self.rows[0], self.ids[0])

        def cond(s):
            i, found = s
            return (i < n_chunks) & ~found

        def body(s):
            i, _ = s
            return i + 1, blocked(self.rows[i], self.ids[i])

        return jax.lax.while_loop(cond, body, (jnp.int32(0), jnp.asarray(False)))[1]


def brute_length(n: int) -> int:
    """Rows brute force pads `n` to: the next of 4, 5, 6 or 7 times a power of two (at most 25%
    more tests; scenes of similar size share the compiled program, as `padded_length` does for the
    structures, whose padding costs memory only)."""
    if n <= 4:
        return max(n, 1)
    power = 1 << (n.bit_length() - 3)  # n / power is in [4, 8)
    return -(-n // power) * power


CHUNK = 2048  # rows tested together (one scan step)


def brute_chunks(n: int, chunk: int = CHUNK) -> tuple[int, int]:
    """(chunks, rows per chunk) for `n` primitives: `brute_length(n)` rows rounded up to whole
    chunks, at least one (so empty scenes work). Every closest-hit ray tests them all."""
    chunk = max(1, min(chunk, brute_length(n)))
    return max(1, -(-brute_length(n) // chunk)), chunk


def build_brute(prims: PrimitiveRows, chunk: int = CHUNK) -> BruteForce:
    """Host build: pad the rows (`brute_chunks`)."""
    n = prims.count
    n_chunks, chunk = brute_chunks(n, chunk)
    rows = np.zeros((n_chunks * chunk, prims.rows.shape[1]), np.float32)
    ids = np.full(n_chunks * chunk, -1, np.int32)
    rows[:n] = prims.rows
    ids[:n] = np.arange(n, dtype=np.int32)
    return BruteForce(
        rows=jnp.asarray(rows.reshape(n_chunks, chunk, -1)),
        ids=jnp.asarray(ids.reshape(n_chunks, chunk)),
        **primitive_counts(prims),
    )
