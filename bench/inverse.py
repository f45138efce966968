"""The inverse renderer at the paper's size: 100K vertices, 13 photos, 6 materials, 7 BRDFs.

Usage: python bench/inverse.py [--materials 6] [--iterations N] [--noise 0.01] [--cache DIR]
       [--specular-fraction 0,0.05] [--irls l1] [--irls-iterations 2]
       [--reweighted-smoothness first_pass]
       [--gram-precision float32] [--unresolved-error 0.5] [--vertex-specular R] [--threads N]
       [--smoothness-huber C]
       [--oracle-lighting 1e-3,1e-4,1e-5]
       [--oracle-reflectance 14] [--no-extrapolation]
       (and the options of --help)

Every option not given on the command line is the workflow's default, the ``inverse:`` block
of config/config.yaml (before 2026-12-20 it was ``InverseOptions()``, whose lighting step made
3 IRLS passes where the workflow makes 2).

The scene is bench/transport.py's self-occluding torus (100 000 vertices, 13 cameras of
800 x 600, about 545 000 samples). The basis is Lambert plus the 6 lobes of the largest k-means
clusters of the MERL Lafortune fits (../shared/data/brdf; Phong lobes of 6 exponents if that
file is absent): 7 basis BRDFs. The truth has 6 materials on angular sectors of the torus with
a per-vertex brightness texture, and a different light per photo (the light probes of
../shared/data/envmaps rotated about +Z, or skies). The observations are the model's own
predictions from the transport rows plus Gaussian noise (``--noise`` relative to each sample):
this measures the solver's time and its convergence at size; accuracy against an independent
renderer is measured on the Mitsuba scenes (bench/inverse_accuracy.py).

Prints one Markdown table: wall time of visibility, transport and each inverse step, the
iterations, the final RMSE against the noise level, albedo PSNR after a per-channel scale,
and the peak resident memory. With ``--oracle-lighting`` it fits no reflectance: it solves one
lighting step with the true reflectance at each smoothness weight given and prints the RMSE
that those lights predict, the floor of a fit with that weight. With ``--oracle-reflectance``
it fits no lights: it runs rounds of the reflectance steps under the true lights and prints
their objective and albedo PSNR per round.
"""

from __future__ import annotations

import argparse
import math
import os
import resource
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import yaml

sys.path.insert(0, str(Path(__file__).resolve().parent))

from transport import scene as torus_scene

from relight import reflectance as refl
from relight import sphere
from relight.brdf import BRDFBasis, Lambert, Phong, basis_from_merl
from relight.haar import haar2d
from relight.imageio import read_photo
from relight.inverse import (
    InverseOptions,
    SampleSet,
    _prepare,
    invert,
    options_from_config,
    photo_ranges,
    with_unresolved_lobes,
)
from relight.lighting import LightingOptions, solve_lighting
from relight.logs import configure
from relight.metrics import psnr_hdr
from relight.synthetic import _rotate_envmap_z, sky_envmap
from relight.threads import map_threads
from relight.transport import Transport, TransportOptions, assemble_transport
from relight.visibility import VisibilityOptions, compute_visibility

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data"


def basis(kind: str = "merl") -> BRDFBasis:
    fits = DATA / "brdf" / "merl_lafortune1_ngan2005.csv"
    if kind == "phong":
        return BRDFBasis((Lambert(), Phong(50), Phong(500)))
    if fits.is_file():
        return basis_from_merl(fits, n_clusters=10, n_lobes=6, shape="phong")[0]
    return BRDFBasis((Lambert(), *(Phong(e) for e in (10, 30, 80, 200, 500, 1500))))


def lights(n_photos: int, n: int, rng: np.random.Generator) -> np.ndarray:
    probes = sorted((DATA / "envmaps").glob("*.hdr")) if (DATA / "envmaps").is_dir() else []
    out = []
    for k in range(n_photos):
        az = float(rng.uniform(0, 2 * math.pi))
        if probes:
            env = _rotate_envmap_z(read_photo(probes[k % len(probes)]).pixels, az, 64)
        else:
            el = float(rng.uniform(0.3, 1.2))
            sun = np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
            env = sky_envmap(64, sun, sun_radius_deg=6.0, sun_radiance=60.0)
        oct_map = sphere.latlong_to_oct(env, n, ss=4)
        out.append(oct_map / oct_map.mean())
    return np.stack(out)


def truth_weights(mesh, n_lobes: int, n_materials: int, rng: np.random.Generator) -> np.ndarray:
    """(V, B, 3): materials on angular sectors, a brightness texture, sparse specular lobes."""
    angle = np.arctan2(mesh.vertices[:, 1], mesh.vertices[:, 0])
    material = ((angle + math.pi) / (2 * math.pi) * n_materials).astype(int) % n_materials
    c = np.zeros((n_materials, n_lobes, 3))
    hues = np.linspace(0, 1, n_materials, endpoint=False)
    for m, hue in enumerate(hues):
        rgb = 0.25 + 0.55 * (0.5 + 0.5 * np.cos(2 * math.pi * (hue - np.array([0, 1, 2]) / 3)))
        c[m, 0] = rgb
        if m % 2:
            c[m, 1 + (m // 2) % (n_lobes - 1)] = 0.3
    texture = 0.75 + 0.5 * rng.uniform(size=mesh.n_vertices)
    return c[material] * texture[:, None, None]


def oracle_lighting(
    transport: Transport,
    samples: SampleSet,
    w_true: np.ndarray,
    clean: np.ndarray,
    rgb: np.ndarray,
    opts: InverseOptions,
    smoothness: list[float],
) -> None:
    """The lighting step with the true reflectance: how close its lights predict the samples.

    Each photo and channel is solved as the fit's lighting step solves it (the same seeded row
    subset, IRLS passes and precision, from a zero start) but with the true basis weights in
    the rows. The RMSE of the lights' predictions over every sample, against the noisy and the
    clean observations, is the floor an alternation with this lighting step can reach.
    """
    n = transport.resolution
    n_photos = samples.n_photos
    setup = _prepare(transport, samples, opts)  # invert's own row subsets and confidences
    ranges, subsets, kappa = setup.ranges, setup.subsets, setup.kappa
    w_samples = w_true[samples.vertex]
    rgb = samples.rgb  # the observations the fit reads (clipped at 0)
    print(
        f"oracle lighting: true reflectance, {sum(len(s) for s in subsets)} rows, "
        f"{opts.lighting.irls_iterations} IRLS passes, {opts.lighting.gram_precision} products; "
        f"noise RMS {float(np.sqrt(np.mean((rgb - clean) ** 2))):.4g}\n"
    )
    print("| smoothness | RMSE against the observations | against the clean radiance | s |")
    print("|---|---|---|---|")
    workers = opts.threads or len(os.sched_getaffinity(0))
    for value in smoothness:
        options = replace(opts.lighting, smoothness=value)

        def task(job: tuple[int, int], options: LightingOptions = options) -> np.ndarray:
            i, ch = job
            sl, sub = ranges[i], subsets[i]
            rows = transport.subset(sl).subset(sub).combined(w_samples[sl][sub][:, :, ch])
            return solve_lighting(
                rows.toarray(), rgb[sl][sub, ch], kappa[sl][sub], n, options, transform="haar"
            ).light

        t0 = time.perf_counter()
        jobs = [(i, ch) for i in range(n_photos) for ch in range(3)]
        maps = map_threads(task, jobs, workers)
        seconds = time.perf_counter() - t0
        pred = np.zeros_like(rgb)
        for i, sl in enumerate(ranges):
            light_i = np.stack(maps[3 * i : 3 * i + 3], axis=-1)
            hat = haar2d(light_i.transpose(2, 0, 1)).transpose(1, 2, 0)
            pred[sl] = transport.subset(sl).radiance(hat, w_samples[sl])
        used = kappa > 0
        rmse = float(np.sqrt(np.mean((pred[used] - rgb[used]) ** 2)))
        rmse_clean = float(np.sqrt(np.mean((pred[used] - clean[used]) ** 2)))
        print(f"| {value:g} | {rmse:.4g} | {rmse_clean:.4g} | {seconds:.1f} |", flush=True)


def oracle_reflectance(
    transport: Transport,
    samples: SampleSet,
    w_true: np.ndarray,
    light: np.ndarray,
    opts: InverseOptions,
    rounds: int,
) -> None:
    """Steps B1 and B2 under the true lights: how fast the reflectance alone converges.

    From the fit's own initialisation (k-means, ``specular_fraction`` 0.05), each round solves
    the blending weights (B1), then the materials (B2), then removes their per-material scale;
    the weights are the confidences (no IRLS). The second run also tries, after each round, the
    step ``x + s (x - x_prev)`` clipped at 0 for both factors, and keeps it where it lowers the
    objective (``s`` grows 1.5 x on success and halves, to at least 1, on failure): the
    extrapolation of alternating least squares. Prints the weighted squared error and the
    albedo PSNR after each round.
    """
    setup = _prepare(transport, samples, opts)
    y, n_v, vertex = setup.y, samples.n_vertices, samples.vertex
    a = np.zeros((len(vertex), transport.n_lobes, 3), dtype=np.float32)
    for i, sl in enumerate(setup.ranges):
        hat = haar2d((light[i] / setup.y_scale).transpose(2, 0, 1)).transpose(1, 2, 0)
        a[sl] = transport.subset(sl).basis_radiance(hat)
    weights = setup.kappa.astype(np.float64)
    observed = setup.valid
    workers = opts.threads or len(os.sched_getaffinity(0))
    c0, beta0 = refl.initial_materials(
        setup.labels,
        setup.cluster_colours,
        np.pi * setup.lambert,
        basis_size=transport.n_lobes,
        specular_fraction=0.05,
    )

    def score_weights(w: np.ndarray) -> tuple[float, float]:
        r = np.einsum("pbc,pbc->pc", a, w[vertex]) - y
        albedo = psnr_hdr(w[observed, 0], w_true[observed, 0], scale=True)
        return float(np.sum(weights[:, None] * r * r)), albedo

    def score(beta: np.ndarray, c: np.ndarray) -> tuple[float, float]:
        return score_weights(refl.vertex_weights(beta, c))

    print(f"objective of the true reflectance (the noise): {score_weights(w_true)[0]:.6g}\n")
    print("| round | objective, alternation | albedo dB | objective, extrapolated | albedo dB |")
    print("|---|---|---|---|---|")
    table: dict[bool, list[tuple[float, float]]] = {}
    for extrapolate in (False, True):
        c, beta = refl.renormalise(c0, beta0)
        previous: tuple[np.ndarray, np.ndarray] | None = None
        step = 1.0
        table[extrapolate] = []
        for _ in range(rounds):
            beta = refl.solve_blending(
                a, y, weights, vertex, c, n_v, l1=0.0, beta0=beta, workers=workers
            ).beta
            c, _ = refl.solve_materials(
                a, y, weights, vertex, beta, n_materials=c.shape[0], workers=workers
            )
            c, beta = refl.renormalise(c, beta)
            value = score(beta, c)
            if extrapolate and previous is not None:
                c_e, beta_e = refl.renormalise(
                    np.maximum(c + step * (c - previous[0]), 0.0),
                    np.maximum(beta + step * (beta - previous[1]), 0.0),
                )
                tried = score(beta_e, c_e)
                previous = (c, beta)
                if tried[0] < value[0]:
                    c, beta, value = c_e, beta_e, tried
                    step = min(1.5 * step, 16.0)
                else:
                    step = max(1.0, step / 2)
            else:
                previous = (c, beta)
            table[extrapolate].append(value)
    for k, ((f0, a0), (f1, a1)) in enumerate(zip(table[False], table[True], strict=True)):
        print(f"| {k + 1} | {f0:.6g} | {a0:.2f} | {f1:.6g} | {a1:.2f} |")


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--materials", type=int, default=6)
    parser.add_argument("--iterations", type=int, default=None)
    parser.add_argument("--noise", type=float, default=0.01)
    parser.add_argument("--resolution", type=int, default=32)
    parser.add_argument("--basis", choices=("merl", "phong"), default="merl")
    parser.add_argument(
        "--cache", type=Path, default=None, help="folder to keep the scene's transport between runs"
    )
    parser.add_argument("--rows-per-texel", type=float, default=None)
    parser.add_argument("--material-iterations", type=int, default=None)
    parser.add_argument("--smoothness", type=float, default=None)
    parser.add_argument(
        "--smoothness-grid",
        type=lambda text: tuple(float(v) for v in text.split(",") if v),
        default=None,
        help="comma-separated candidates for hold-out selection ('' for a fixed weight)",
    )
    parser.add_argument("--blend-l1", type=float, default=None)
    parser.add_argument(
        "--extrapolation",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="the extrapolated material step (InverseOptions.extrapolation; on in the workflow)",
    )
    parser.add_argument("--irls", choices=("l1", "huber", "none"), default=None)
    parser.add_argument("--irls-iterations", type=int, default=None)
    parser.add_argument(
        "--reweighted-smoothness", choices=("first_pass", "each_pass"), default=None
    )
    parser.add_argument("--gram-precision", choices=("float32", "float64"), default=None)
    parser.add_argument("--unresolved-error", type=float, default=None)
    parser.add_argument("--vertex-specular", type=float, default=None)
    parser.add_argument("--smoothness-huber", type=float, default=None)
    parser.add_argument("--threads", type=int, default=None, help="default: every core")
    parser.add_argument(
        "--oracle-lighting",
        type=lambda text: [float(v) for v in text.split(",")],
        default=None,
        metavar="S1,S2,...",
        help="instead of the fit: one lighting step with the true reflectance at each of these "
        "smoothness weights, and the RMSE its lights predict (the floor the fit can reach)",
    )
    parser.add_argument(
        "--oracle-reflectance",
        type=int,
        default=None,
        metavar="ROUNDS",
        help="instead of the fit: ROUNDS of steps B1 and B2 under the true lights, from the fit's "
        "initialisation, plainly and with an extrapolated step after each round",
    )
    parser.add_argument(
        "--specular-fraction",
        type=lambda text: [float(v) for v in text.split(",")],
        default=None,
        help="comma-separated specular starts (default: the InverseOptions default)",
    )
    args = parser.parse_args()
    configure(None)
    rng = np.random.default_rng(0)
    n = args.resolution
    t0 = time.perf_counter()
    mesh, vertex, views, photo = torus_scene()
    t_sample = time.perf_counter() - t0
    b = basis(args.basis)
    cached = None if args.cache is None else args.cache / f"transport_{args.basis}_{n}.npz"
    t0 = time.perf_counter()
    vis = compute_visibility(
        mesh.vertices, mesh.faces, mesh.normals, mesh.valid, VisibilityOptions(resolution=n)
    )
    t_vis = time.perf_counter() - t0
    t0 = time.perf_counter()
    if cached is not None and cached.is_file():
        transport = Transport.load(cached)
        t_transport = math.nan  # not measured in this run
    else:
        transport = assemble_transport(
            b,
            mesh.normals[vertex],
            views,
            lambda s: vis.fraction(vertex[s]),
            TransportOptions(resolution=n, keep=128),
        )
        t_transport = time.perf_counter() - t0
        if cached is not None:
            cached.parent.mkdir(parents=True, exist_ok=True)
            transport.save(cached)
    n_photos = int(photo.max()) + 1
    light = lights(n_photos, n, rng)
    w_true = truth_weights(mesh, len(b), args.materials, rng)
    rgb = np.zeros((len(vertex), 3))
    for i, sl in enumerate(photo_ranges(photo, n_photos)):
        hat = haar2d(light[i].transpose(2, 0, 1)).transpose(1, 2, 0)
        rgb[sl] = transport.subset(sl).radiance(hat, w_true[vertex[sl]])
    clean = rgb.copy()
    rgb *= 1.0 + args.noise * rng.normal(size=rgb.shape)
    samples = SampleSet(
        vertex=vertex,
        photo=photo,
        rgb=np.maximum(rgb, 0.0),
        confidence=np.ones(len(vertex)),
        n_vertices=mesh.n_vertices,
        n_photos=n_photos,
    )
    # The workflow's defaults (config/config.yaml), which is what a user's run solves with.
    defaults = yaml.safe_load((ROOT / "config" / "config.yaml").read_text())["inverse"]
    # Its samples are the model's own predictions at the vertices: no footprint blurs them.
    defaults["albedo_deblur"] = False
    if args.irls is not None:
        defaults["irls"] = args.irls
    if args.irls_iterations is not None:
        defaults["irls_iterations"] = args.irls_iterations
    if args.reweighted_smoothness is not None:
        defaults["reweighted_smoothness"] = args.reweighted_smoothness
    if args.gram_precision is not None:
        defaults["gram_precision"] = args.gram_precision
    if args.threads is not None:
        defaults["threads"] = args.threads
    opts = options_from_config(defaults, args.materials)
    if args.iterations:
        opts.max_iterations = args.iterations
    if args.rows_per_texel:
        opts.lighting_rows_per_texel = args.rows_per_texel
    if args.material_iterations:
        opts.material_iterations = args.material_iterations
    if args.specular_fraction is not None:
        opts = replace(opts, specular_fraction=args.specular_fraction)
    if args.blend_l1 is not None:
        opts.blend_l1 = args.blend_l1
    if args.extrapolation is not None:
        opts.extrapolation = args.extrapolation
    if args.smoothness is not None:
        opts.lighting = replace(opts.lighting, smoothness=args.smoothness)
    if args.smoothness_grid is not None:
        opts.lighting = replace(opts.lighting, smoothness_grid=args.smoothness_grid)
    if args.smoothness_huber is not None:
        opts.lighting = replace(opts.lighting, smoothness_huber=args.smoothness_huber)
    if args.unresolved_error is not None:
        opts.unresolved_error = args.unresolved_error
    if args.vertex_specular is not None:
        opts.vertex_specular = args.vertex_specular
    opts = with_unresolved_lobes(opts, b, n)
    if args.oracle_lighting:
        oracle_lighting(transport, samples, w_true, clean, rgb, opts, args.oracle_lighting)
        return
    if args.oracle_reflectance:
        oracle_reflectance(transport, samples, w_true, light, opts, args.oracle_reflectance)
        return
    t0 = time.perf_counter()
    result = invert(transport, samples, opts)
    t_inverse = time.perf_counter() - t0
    observed = result.observed
    albedo = psnr_hdr(result.weights[observed, 0], w_true[observed, 0], scale=True)
    noise_rms = float(np.sqrt(np.mean((rgb - clean) ** 2)))
    peak_gib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20
    s = result.seconds
    # the history entry of the fit returned (the last one, unless it raised the objective)
    kept = next(h for h in reversed(result.history) if not h.get("discarded"))
    print(
        f"{mesh.n_vertices} vertices, {len(vertex)} samples, {n_photos} photos, "
        f"{args.materials} materials, {len(b)} basis BRDFs ({', '.join(b.names)}), n = {n}, "
        f"K = 128; {os.cpu_count()} cores, {time.strftime('%Y-%m-%d')}\n"
    )
    print("| quantity | value |\n|---|---|")
    rows = [
        ("sampling the 13 photos (setup, not timed below)", f"{t_sample:.1f} s"),
        ("visibility", f"{t_vis:.1f} s"),
        ("transport assembly", f"{t_transport:.1f} s"),
        ("inverse: initialisation", f"{s['init']:.1f} s"),
        ("inverse: lighting steps", f"{s['lighting']:.1f} s"),
        ("inverse: basis radiance + IRLS weights", f"{s['basis']:.1f} s"),
        ("inverse: blending weights (B1)", f"{s['blending']:.1f} s"),
        ("inverse: materials + gauge (B2, B3)", f"{s['materials']:.1f} s"),
        ("inverse: extrapolated tries", f"{s.get('extrapolation', 0.0):.1f} s"),
        ("inverse total", f"{t_inverse:.1f} s"),
        ("transport + inverse", f"{t_transport + t_inverse:.1f} s"),
        ("outer iterations (converged)", f"{result.iterations} ({result.converged})"),
        ("final RMSE / noise RMS", f"{kept['rmse']:.4g} / {noise_rms:.4g}"),
    ]
    if kept is not result.history[-1]:  # the last iteration raised the objective: discarded
        rows.insert(
            -1,
            (
                "iteration the fit ends with (the next one raised the objective)",
                str(kept["iteration"]),
            ),
        )
    if result.unresolved:  # the returned model's RMSE, after the unresolved lobes' step
        counts = np.bincount(samples.photo[samples.confidence > 0], minlength=n_photos)
        after = float(np.sqrt(counts @ (result.photo_rmse**2).mean(axis=1) / counts.sum()))
        step = result.unresolved
        rows += [
            (
                "unresolved lobes' blending step (lobes; seconds)",
                f"{step['lobes']}; {step['seconds']:.1f} s",
            ),
            ("RMSE after it", f"{after:.4g}"),
        ]
    rows += [
        ("albedo PSNR (per-channel scale)", f"{albedo:.2f} dB"),
        ("peak resident memory", f"{peak_gib:.1f} GiB"),
    ]
    chosen = [v for d in result.lighting for v in d.get("smoothness") or []]
    if args.smoothness_grid:
        values, counts = np.unique(np.round(np.log10(chosen), 2), return_counts=True)
        rows.append(
            (
                "smoothness chosen in the last iteration (log10: solves)",
                ", ".join(f"{v:g}: {c}" for v, c in zip(values, counts, strict=True)),
            )
        )
    for name, value in rows:
        print(f"| {name} | {value} |")


if __name__ == "__main__":
    main()
