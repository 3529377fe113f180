"""Classical coagulation theory (Smoluchowski) and the observables to compare with it.

docs/physics.md 14. Kernels K (m^3/s) for a pair of spheres, sticking probability 1, no
hydrodynamic interaction; with number concentration n (1/m^3) the collision rate per
unit volume is K n_1 n_2 for two populations and (1/2) K n^2 within one, and a
monodisperse start with a constant kernel decays as N(t) = N_0 / (1 + K n_0 t / 2).

* Brownian (perikinetic, continuum): K_B = 2 pi (d_1 + d_2)(D_1 + D_2), with the
  Stokes-Einstein D = k T C_c / (3 pi mu d); 8 k T / (3 mu) for equal spheres, no slip.
* Shear (orthokinetic): K_G = (4/3) G (r_1 + r_2)^3.
* Differential sedimentation: K_S = pi (r_1 + r_2)^2 |v_t1 - v_t2|.

The helpers at the end work on the frames of a run (``RunData.frames`` or
``RunResult.frames``: ``time``, ``position``, ``alive``, ``n_primary`` ... with the
frame as first axis; ensemble frames with a leading batch axis are accepted where
noted) and are plain NumPy (host side).
"""

from __future__ import annotations

import math

import numpy as np

from jaxcoh.presets import BOLTZMANN


# --------------------------------------------------------------------------- kernels
def diffusion_coefficient(params, diameter, cunningham: bool = False):
    """Stokes-Einstein D = k T C_c / (3 pi mu d) (m^2/s); C_c = 1 without slip.

    The same mobility as the step's drag rate (``jaxcoh.fluid.coefficients``), so the
    simulated diffusion matches it (fluctuation-dissipation).
    """
    from jaxcoh import fluid

    d = np.asarray(diameter, dtype=float)
    cc = np.asarray(fluid.cunningham(d, float(params.mean_free_path))) if cunningham \
        else 1.0
    kt = BOLTZMANN * float(params.temperature)
    return kt * cc / (3.0 * math.pi * float(params.fluid_viscosity) * d)


def brownian_kernel(params, d1, d2=None, cunningham: bool = False):
    """K_B = 2 pi (d_1 + d_2)(D_1 + D_2) (m^3/s), continuum regime."""
    d2 = d1 if d2 is None else d2
    dd1 = diffusion_coefficient(params, d1, cunningham)
    dd2 = diffusion_coefficient(params, d2, cunningham)
    return 2.0 * math.pi * (np.asarray(d1) + np.asarray(d2)) * (dd1 + dd2)


def brownian_kernel_transient(params, d1, t, d2=None, cunningham: bool = False):
    """Smoluchowski's time-dependent kernel K_B (1 + R / sqrt(pi D_12 t)) (m^3/s).

    R = (d_1 + d_2)/2, D_12 = D_1 + D_2: the flux to an absorbing sphere from a
    uniform start. The transient raises the rate over the first halving of N by
    about 4 sqrt(phi) (phi: volume fraction), so it matters above phi ~ 1e-4.
    """
    d2 = d1 if d2 is None else d2
    r = 0.5 * (np.asarray(d1) + np.asarray(d2))
    d12 = diffusion_coefficient(params, d1, cunningham) + diffusion_coefficient(
        params, d2, cunningham)
    t = np.asarray(t, dtype=float)
    return brownian_kernel(params, d1, d2, cunningham) * (
        1.0 + r / np.sqrt(math.pi * d12 * np.maximum(t, 1e-300)))


def shear_kernel(shear_rate, r1, r2=None):
    """K_G = (4/3) G (r_1 + r_2)^3 (m^3/s); (32/3) G a^3 for equal spheres."""
    r2 = r1 if r2 is None else r2
    return (4.0 / 3.0) * abs(shear_rate) * (np.asarray(r1) + np.asarray(r2)) ** 3


def sedimentation_kernel(r1, r2, v_t1, v_t2):
    """K_S = pi (r_1 + r_2)^2 |v_t1 - v_t2| (m^3/s), collision efficiency 1."""
    dv = np.linalg.norm(np.atleast_1d(np.asarray(v_t1) - np.asarray(v_t2)), axis=-1)
    return math.pi * (np.asarray(r1) + np.asarray(r2)) ** 2 * dv


def monodisperse_count(n0_count, k, volume, t):
    """N(t) = N_0 / (1 + K n_0 t / 2), n_0 = N_0 / volume (constant kernel)."""
    n0 = n0_count / volume
    return n0_count / (1.0 + 0.5 * k * n0 * np.asarray(t, dtype=float))


def monodisperse_count_transient(params, diameter, n0_count, volume, t,
                                 cunningham: bool = False):
    """N(t) with Smoluchowski's transient kernel (equal spheres, d(1/N)/dt = K(t)/2V):

    1/N = 1/N_0 + (K_B / 2V) (t + 2 R sqrt(t / (pi D_12))), R = d, D_12 = 2 D.
    """
    k = brownian_kernel(params, diameter, cunningham=cunningham)
    d12 = 2.0 * diffusion_coefficient(params, diameter, cunningham)
    t = np.asarray(t, dtype=float)
    r = np.asarray(diameter)
    extra = 2.0 * r * np.sqrt(np.maximum(t, 0.0) / (math.pi * d12))
    return 1.0 / (1.0 / n0_count + 0.5 * k / volume * (t + extra))


# ------------------------------------------------------------------------ observables
def _region_mask(position, region):
    if region is None:
        return np.ones(position.shape[:-1], bool)
    lo, hi = (np.asarray(b, dtype=float) for b in region)
    return np.all((position >= lo) & (position <= hi), axis=-1)


def agglomerate_count(frames, region=None):
    """Number of bodies (agglomerates, primaries included) in each frame.

    Args:
      frames: run frames (``alive``, ``position``), frame axis first; a leading
        batch axis (ensemble) is summed over.
      region: optional ``(lo, hi)`` corners (m): count only bodies whose centre
        lies inside.

    Returns:
      (n_frames,) counts.
    """
    alive = np.asarray(frames["alive"], bool)
    inside = alive if region is None else alive & _region_mask(
        np.asarray(frames["position"]), region)
    counts = inside.sum(axis=-1)
    return counts.sum(axis=0) if counts.ndim > 1 else counts


def merge_events(frames, region=None):
    """Merges between consecutive frames, optionally located in ``region``.

    A merge shows as a slot whose ``n_primary`` grew; it is located at that slot's
    centre in the later frame. Returns (n_frames - 1,) counts (summed over a leading
    batch axis). More than one merge of one slot between frames counts once, so
    record often enough that this is rare.
    """
    n_prim = np.asarray(frames["n_primary"])
    grew = (n_prim[..., 1:, :] > n_prim[..., :-1, :]) & np.asarray(
        frames["alive"], bool)[..., 1:, :]
    if region is not None:
        grew &= _region_mask(np.asarray(frames["position"])[..., 1:, :, :], region)
    counts = grew.sum(axis=-1)
    return counts.sum(axis=0) if counts.ndim > 1 else counts


def collision_rate(frames, volume, region=None, key="merges"):
    """Collision (merge) rate per unit volume between frames (1/(m^3 s)).

    Args:
      frames: run frames; ``key`` names a cumulative counter (``"merges"`` or
        ``"collisions"``) used when ``region`` is None; with a region the merges
        located in it (:func:`merge_events`) are used.
      volume: the volume counted (m^3): the box (times the batch size), or the
        region's.

    Returns:
      (t_mid, rate): mid-times of the frame intervals and the rate there.
    """
    t = np.asarray(frames["time"])
    t = t.reshape(-1, t.shape[-1])[0]
    if region is None:
        c = np.asarray(frames[key])
        c = c.reshape(-1, c.shape[-1]).sum(axis=0)
        events = np.diff(c)
    else:
        events = merge_events(frames, region)
    dt = np.diff(t)
    return 0.5 * (t[1:] + t[:-1]), events / (dt * volume)


def expected_collisions(kernel, volume, duration, n1, n2=None):
    """Collisions expected at a constant kernel (count, dimensionless).

    ``(1/2) K n1^2 V t`` within one population (``n2`` None: each pair once) or
    ``K n1 n2 V t`` between two. Args: ``kernel`` K (m^3/s), ``volume`` V (m^3) in
    which the events are counted, ``duration`` t (s), number concentrations
    ``n1``, ``n2`` (1/m^3). Holds while the concentrations stay near their initial
    values (collision probability per particle over t small).
    """
    k = np.asarray(kernel, dtype=float)
    if n2 is None:
        return 0.5 * k * float(n1) ** 2 * float(volume) * float(duration)
    return k * float(n1) * float(n2) * float(volume) * float(duration)


def rate_ratio(events, kernel, volume, duration, n1, n2=None):
    """A measured collision count against a kernel, with its Poisson error.

    Use it on your own runs, e.g. with the merges of :func:`merge_events` located
    in an inner region (so that walls do not remove partners), against
    :func:`shear_kernel`, :func:`sedimentation_kernel` or :func:`brownian_kernel`.

    Args:
      events: collisions counted (summed over frames and batch members).
      kernel, volume, duration, n1, n2: as :func:`expected_collisions`.

    Returns:
      dict ``events``, ``expected``, ``ratio`` (events / expected) and ``error``
      (the ratio's Poisson standard error, sqrt(events) / expected).
    """
    events = float(np.sum(events))
    expected = float(expected_collisions(kernel, volume, duration, n1, n2))
    return dict(events=events, expected=expected, ratio=events / expected,
                error=math.sqrt(max(events, 1.0)) / expected)


def size_distribution(frames, k=-1):
    """(values, counts): bodies with 1, 2, 3, ... primaries in frame ``k``."""
    n = np.asarray(frames["n_primary"])[..., k, :]
    alive = np.asarray(frames["alive"], bool)[..., k, :]
    return np.unique(n[alive], return_counts=True)


def kernel_on_distribution(kernel, sizes, counts):
    """Mean kernel over all pairs of a size distribution, sum_ij n_i n_j K_ij / N^2.

    ``kernel(i, j)`` takes the primary counts of the two bodies (e.g. a Brownian
    kernel with d ~ i^(1/3)); compare the simulated rate with (1/2) <K> n^2 past the
    first halving, where the monodisperse solution no longer applies.
    """
    sizes = np.asarray(sizes, float)
    counts = np.asarray(counts, float)
    kij = np.array([[kernel(a, b) for b in sizes] for a in sizes])
    return float(counts @ kij @ counts / counts.sum() ** 2)


def compare(frames, kernel, volume, region=None):
    """Simulated agglomerate count against the monodisperse solution for ``kernel``.

    Returns a dict: ``time``, ``count`` (simulated), ``theory``
    (N_0 / (1 + K n_0 t / 2)), ``ratio`` (count / theory) and ``t_half`` (the
    theory's halving time 2 / (K n_0)).
    """
    t = np.asarray(frames["time"])
    t = t.reshape(-1, t.shape[-1])[0]
    count = agglomerate_count(frames, region)
    theory = monodisperse_count(count[0], kernel, volume, t - t[0])
    return dict(time=t, count=count, theory=theory, ratio=count / theory,
                t_half=2.0 * volume / (kernel * count[0]))


# --------------------------------------------------------------------------- figure
def plot_count(result: dict, path, title="Brownian coagulation", transient=None):
    """Figure: simulated count against N_0 / (1 + K n_0 t / 2) (:func:`compare`)."""
    import matplotlib.pyplot as plt

    from jaxcoh import plot  # sets the Agg backend

    fig, ax = plt.subplots(figsize=(6, 4))
    t = result["time"] - result["time"][0]
    ax.plot(t, result["count"], "o", ms=3, label="simulated")
    ax.plot(t, result["theory"], "-", label="N0 / (1 + K n0 t / 2)")
    if transient is not None:
        ax.plot(t, transient, "--", label="with Smoluchowski transient")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("number of agglomerates")
    ax.set_title(title)
    ax.legend()
    return plot._save(fig, path)


def figure(run, path):
    """Count against Smoluchowski for a run of equal spheres (e.g. the ``brownian``
    case): ``run`` is a run directory or :class:`jaxcoh.io.RunData`."""
    from jaxcoh import io

    d = run if isinstance(run, io.RunData) else io.load_run(run)
    f = d.frames
    alive0 = np.asarray(f["alive"][0], bool)
    diameter = 2.0 * float(np.asarray(f["radius"][0])[alive0][0])
    volume = float(np.prod(d.config.box))
    k = float(brownian_kernel(d.params, diameter, cunningham=d.config.cunningham))
    res = compare(f, k, volume)
    tr = monodisperse_count_transient(d.params, diameter, res["count"][0], volume,
                                      res["time"] - res["time"][0],
                                      cunningham=d.config.cunningham)
    return plot_count(res, path, transient=tr)
