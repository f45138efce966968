"""Shared fixtures of the stability stress corpus: the base scene and a cache of its fits.

The fast subset runs in the default test run (CI); ``RELIGHT_STRESS=full`` adds every level
of every sweep (:data:`tests.stability.cases.LEVELS`). Fits are cached per test session and
worker, so a sweep's smoothness test reuses the levels its per-level tests computed (each
test class is one ``xdist_group``, hence one worker).
"""

from __future__ import annotations

import os
from collections.abc import Callable

import pytest
from threadpoolctl import threadpool_limits

from . import cases
from .scene import Fit, Scene, build_scene

#: True when the full sweep is asked for.
FULL = os.environ.get("RELIGHT_STRESS", "").strip().lower() == "full"

#: Marks a case or level that only the full sweep runs.
full_only = pytest.mark.skipif(
    not FULL, reason="full stress sweep only: set RELIGHT_STRESS=full to run it"
)


def levels(kind: str) -> list[float]:
    """The levels of sweep ``kind`` that this run covers (fast subset, or all with FULL)."""
    fast, full = cases.LEVELS[kind]
    return list(full if FULL else fast)


class Corpus:
    """The base scene and its fits, each computed once per worker.

    Parameters
    ----------
    scene : Scene
    """

    def __init__(self, scene: Scene) -> None:
        self.scene = scene
        self._fits: dict[tuple[str, object], Fit] = {}
        self._scenes: dict[str, Scene] = {"base": scene}

    def variant(self, name: str) -> Scene:
        """The scene ``"same_light"`` or ``"rare"`` (15 vertices of a third material)."""
        if name not in self._scenes:
            builders: dict[str, Callable[[], Scene]] = {
                "same_light": lambda: build_scene(same_light=True),
                "rare": lambda: build_scene(rare_vertices=15),
            }
            self._scenes[name] = builders[name]()
        return self._scenes[name]

    def fit(self, key: tuple[str, object], make: Callable[[], Fit]) -> Fit:
        """The cached fit ``key``, made by ``make()`` the first time."""
        if key not in self._fits:
            # one BLAS thread: the test workers share the cores (the lighting solves already
            # run on one each)
            with threadpool_limits(limits=1, user_api="blas"):
                self._fits[key] = make()
        return self._fits[key]

    def clean(self) -> Fit:
        """The fit of the unperturbed observations."""
        return self.fit(("clean", 0.0), lambda: cases.clean(self.scene))

    def sweep(self, kind: str, level: float) -> Fit:
        """Sweep ``kind`` at ``level`` (level 0 of the noise and interreflection sweeps is the
        clean fit itself)."""
        if level == 0 and kind in ("noise", "interreflection"):
            return self.clean()
        return self.fit((kind, level), lambda: cases.SWEEPS[kind](self.scene, level))


@pytest.fixture(scope="session")
def corpus() -> Corpus:
    """The base scene (642 vertices, 8 photos, n = 8) and its fit cache."""
    return Corpus(build_scene())


@pytest.fixture
def report(record_property: Callable[[str, object], None]) -> Callable[..., None]:
    """``report(case, level, fit)``: print the fit's table row and record its measures.

    The values land in the JUnit XML (``--junitxml``) as properties and in the captured
    output (shown with ``-rP``).
    """

    def _report(case: str, level: str, f: Fit) -> None:
        print(f.row(case, level), f.extra)
        for name in ("albedo_psnr", "light_error", "direction_error_deg", "condition", "seconds"):
            record_property(name, getattr(f, name))
        record_property("rmse_over_noise", f.rmse_over_noise)
        for name, value in f.extra.items():
            record_property(name, value)

    return _report
