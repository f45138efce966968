"""The octahedral map resolution a scene needs, from the sharpest lobe of its basis BRDFs.

``visibility.resolution: auto`` resolves here. The texels of the n x n full-sphere map
subtend ``sqrt(4 pi) / n`` radians on average; a lobe of angular standard deviation ``sigma``
(:attr:`relight.brdf.LobeSupport.sigma`) reveals lighting detail down to about ``sigma`` and no
finer, so the map needs texels no wider than the sharpest lobe of the basis:

    n = the smallest power of two >= MIN_RESOLUTION with sqrt(4 pi) / n <= sigma_min,

capped at ``max_resolution`` (``visibility.max_resolution``, 32 in the workflow's defaults, at
most MAX_RESOLUTION). A Lambert-only basis has no lobe and gets MIN_RESOLUTION. The default cap
of 32 keeps the demo's Phong 50 + 500 basis at n = 32 (Phong 500 there: 39.5 dB against 50.0 at
64, for 4.7 x the visibility and 7.6 x the transport time) and gives a diffuse scene 16.

The rule was checked against Mitsuba 3 (the forward model's PSNR-H at the 3 003 visible
vertices of the procedural test object under the Uffizi probe, noise of the 4 096-path
reference removed; ``docs/benchmarks.md``, "Map resolution per material"): at the resolution it
picks every material reaches 40 dB (an RMS error of 1 % of the peak; Lambert 39.8 dB, 40.1 with
2 x 2 rays per texel), and one step coarser falls short of 40 dB for every material but Phong
N = 200, for which the rule is one step conservative.

======================  =========  =====  =====  =====  =====  ====
material                sigma      n=8    n=16   n=32   n=64   rule
======================  =========  =====  =====  =====  =====  ====
Lambert (albedo 0.6)    --         32.3   39.8   50.7   55.8   16
0.25 + 0.5 Phong 10     0.316      35.5   42.5   54.9   66.8   16
0.25 + 0.5 Phong 50     0.141      30.4   39.2   49.7   59.3   32
0.25 + 0.5 Phong 200    0.071      26.7   35.0   43.9   55.1   64
0.25 + 0.5 Phong 500    0.045      25.5   32.4   39.5   50.0   64
======================  =========  =====  =====  =====  =====  ====
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from relight.brdf import BRDFBasis

__all__ = [
    "AUTO",
    "MAX_RESOLUTION",
    "MIN_RESOLUTION",
    "ResolutionChoice",
    "resolution_for_sigma",
    "resolve_resolution",
    "unresolved_lobes",
]

#: The value of ``visibility.resolution`` that asks for :func:`resolve_resolution`'s rule.
AUTO = "auto"
#: Smallest map ``auto`` picks: what a Lambert-only basis gets (39.8 dB against Mitsuba).
MIN_RESOLUTION = 16
#: Largest map ``auto`` picks: n = 64 already costs 4x the visibility rays of n = 32 and 15x
#: the transport time per sample (docs/benchmarks.md, "Transport assembly").
MAX_RESOLUTION = 64
# Cut of the lobe supports asked for: only sigma is used, which does not depend on it.
_CUT = 1e-3


@dataclass(frozen=True, kw_only=True)
class ResolutionChoice:
    """The map resolution of a scene and why.

    Attributes
    ----------
    resolution : int
        Side n of the octahedral map, a power of two.
    requested : int or str
        What the configuration asked for: an int, or ``"auto"``.
    sharpest : str or None
        Name of the basis lobe that set n (``auto`` only; None for Lambert-only or an int).
    sigma : float or None
        That lobe's angular standard deviation, radians.
    reason : str
        One line for the job log.
    """

    resolution: int
    requested: int | str
    sharpest: str | None
    sigma: float | None
    reason: str

    def as_dict(self) -> dict[str, Any]:
        """The fields as a JSON-able dict."""
        return {
            "resolution": self.resolution,
            "requested": self.requested,
            "sharpest": self.sharpest,
            "sigma": self.sigma,
            "reason": self.reason,
        }


def _check_cap(max_resolution: object) -> int:
    if (
        isinstance(max_resolution, bool)
        or not isinstance(max_resolution, int)
        or max_resolution not in (16, 32, 64)
    ):
        raise ValueError(f"visibility.max_resolution={max_resolution!r} but expected 16, 32 or 64")
    return max_resolution


def resolution_for_sigma(sigma: float | None, max_resolution: int = MAX_RESOLUTION) -> int:
    """The smallest power-of-two n in [MIN_RESOLUTION, max_resolution] whose texels
    (``sqrt(4 pi) / n`` radians) are no wider than ``sigma``.

    Parameters
    ----------
    sigma : float or None
        Angular standard deviation of the sharpest lobe, radians, > 0; None (no lobe):
        MIN_RESOLUTION.
    max_resolution : int, default MAX_RESOLUTION
        The largest n returned: 16, 32 or 64.

    Returns
    -------
    int

    Raises
    ------
    ValueError
        If ``sigma`` is not a positive finite number or None, or ``max_resolution`` is not
        16, 32 or 64.
    """
    cap = _check_cap(max_resolution)
    if sigma is None:
        return MIN_RESOLUTION
    if (
        isinstance(sigma, bool)
        or not isinstance(sigma, int | float)
        or not math.isfinite(sigma)
        or sigma <= 0
    ):
        raise ValueError(f"{sigma=} but expected a positive finite angle in radians or None")
    n = MIN_RESOLUTION
    while n < cap and math.sqrt(4 * math.pi) / n > sigma:
        n *= 2
    return n


def resolve_resolution(
    requested: object, basis: BRDFBasis | None = None, *, max_resolution: int = MAX_RESOLUTION
) -> ResolutionChoice:
    """The map resolution for ``visibility.resolution``: an int as given, or ``"auto"``.

    Parameters
    ----------
    requested : int or "auto"
        A power of two >= 2, or ``"auto"``.
    basis : BRDFBasis, optional
        The scene's basis BRDFs (:func:`relight.model.basis_from_config`); required with
        ``"auto"``.
    max_resolution : int, default MAX_RESOLUTION
        The largest n ``"auto"`` picks (``visibility.max_resolution``; the workflow's default
        is 32): 16, 32 or 64.

    Returns
    -------
    ResolutionChoice

    Raises
    ------
    ValueError
        If ``requested`` is neither a power of two >= 2 nor ``"auto"``, or ``"auto"`` comes
        without a basis.
    """
    if isinstance(requested, int) and not isinstance(requested, bool):
        if requested >= 2 and requested & (requested - 1) == 0:
            return ResolutionChoice(
                resolution=requested,
                requested=requested,
                sharpest=None,
                sigma=None,
                reason=f"visibility.resolution: {requested} (as configured)",
            )
    if requested != AUTO:
        raise ValueError(
            f"visibility.resolution={requested!r} but expected 'auto' or a power of two >= 2"
        )
    cap = _check_cap(max_resolution)
    if not isinstance(basis, BRDFBasis):
        raise ValueError("visibility.resolution 'auto' needs the scene's basis BRDFs")
    widths = [
        (support.sigma, lobe.name)
        for lobe in basis.lobes
        if (support := lobe.support(_CUT)) is not None
    ]
    if not widths:
        n = resolution_for_sigma(None)
        return ResolutionChoice(
            resolution=n,
            requested=AUTO,
            sharpest=None,
            sigma=None,
            reason=(
                f"visibility.resolution auto: n = {n}, the smallest, since the basis "
                f"({', '.join(basis.names)}) has no specular lobe"
            ),
        )
    sigma, name = min(widths)
    n = resolution_for_sigma(sigma, cap)
    capped = f" (visibility.max_resolution {cap})" if math.sqrt(4 * math.pi) / n > sigma else ""
    return ResolutionChoice(
        resolution=n,
        requested=AUTO,
        sharpest=name,
        sigma=float(sigma),
        reason=(
            f"visibility.resolution auto: n = {n}{capped}, texels of "
            f"{math.degrees(math.sqrt(4 * math.pi) / n):.1f} deg for the sharpest lobe "
            f"{name} (sigma {math.degrees(sigma):.1f} deg)"
        ),
    )


def unresolved_lobes(basis: BRDFBasis, n: int) -> tuple[int, ...]:
    """Indices of the basis lobes sharper than the texels of an n x n map.

    Parameters
    ----------
    basis : BRDFBasis
        The scene's basis BRDFs.
    n : int
        Side of the octahedral map (>= 1).

    Returns
    -------
    tuple of int
        Every ``b`` whose lobe's angular standard deviation ``sigma`` is below the mean texel
        width ``sqrt(4 pi) / n``, so that the transport at n misplaces its highlights (Phong
        500 at n = 32: 39.5 dB against 50.0 at 64, the module's table). Phong 500 stays listed
        at n = 64 (texels of 3.2 degrees, sigma 2.6), the largest n that
        :func:`resolution_for_sigma` picks. Lambert and lobes without a support are never
        listed.

    Raises
    ------
    ValueError
        If ``basis`` is not a BRDFBasis or ``n`` not a positive integer.
    """
    if not isinstance(basis, BRDFBasis):
        raise ValueError(f"basis={basis!r} but expected a BRDFBasis")
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise ValueError(f"{n=} but expected a positive integer")
    width = math.sqrt(4 * math.pi) / n
    return tuple(
        b
        for b, lobe in enumerate(basis.lobes)
        if (support := lobe.support(_CUT)) is not None and support.sigma < width
    )
