"""``telepick bench detection``: ours vs Open3D FPFH + RANSAC + ICP on the same twin scenes.

Scenes come from :mod:`telepick.detector.scenes` (single views and fused scans, seeds 0..N-1,
3-8 objects, camera elevation varied; and cluttered single views, 4-7 objects packed together and
seen from 25-35 deg, for 0-60% occlusion). Recall and precision are also given per occlusion
bucket (<10%, 10-30%, 30-50%, >50%). A detection is correct when its MSSD (the
largest distance any model vertex moves between the estimated and the true pose, least over the
model's symmetries, found by self-registration: :func:`symmetries`) is below 0.1 x the
object's diameter. Printed: recall, precision, mean translation/rotation error of the correct
ones and time per scene for both methods, the paper's Table 1 in form (keypoints on model and
scene, ISS vs Harris-3D), and with ``--instances N`` the time of a 10-template request shared by
N worker processes against one (shared as the service shares it: by cost, ``sharing.deal``).

``--unseen N`` adds N single views, N fused scans and N cluttered views of parts that nothing
ships (made up per scene by :func:`~telepick.detector.scenes.unseen_parts`), detected as
``telepick detect`` does it: the scene (bare points) and the five parts written to PLY files and
read back by ``detect_files`` (units inferred, templates prepared anew: its ``time_s``), every
part a template in every scene; and timed again with the templates in its cache, as the CLI's
later runs on the same templates find them (``seconds_per_scene_cached``). ``--parts FILE...``
makes those scenes of the user's own meshes instead (:func:`read_parts`; five drawn per scene by
its seed, all of them when fewer, so a template may have several instances): the issue's check
("meshes the detector was not tuned on") on whatever meshes one has.

The per-scene times are one detector's, on ``DetectionConfig.workers`` threads (default 2).
The scale-out runs its instances with ``workers=1`` each (one instance per core, as it is
deployed), so that it measures how well a request's templates are shared among instances, not
an instance's own threads.
"""

from __future__ import annotations

import functools
import itertools
import json
import logging
import time
from collections.abc import Mapping, Sequence
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from telepick.errors import InputError
from telepick.objectdb.files import LoadedModel, load_model
from telepick.robot.assets import asset_path, object_catalogue, read_mesh
from telepick.transforms import rotation_angle_deg

from .config import DetectionConfig, part_diameter
from .detector import Detector
from .keypoints import iss_keypoints
from .offline import detect_files, file_scale
from .scenes import TwinScene, make_scene, unseen_parts
from .sharing import deal
from .surface import downsample
from .template_cache import TemplateCache

__all__ = ["baseline_detect", "bench_scene", "mssd", "read_parts", "run_bench", "score", "symmetric_errors", "symmetries", "unseen_scene", "write_parts"]

log = logging.getLogger("telepick.detector")


def symmetries(vertices: np.ndarray, triangles: np.ndarray | None = None, *, tolerance: float = 0.015,
               step_deg: float = 10.0, max_sym_disc_step: float = 0.01) -> np.ndarray:
    """Symmetry set ``(S, 4, 4)`` of a model, by self-registration (identity first).

    Candidates are turns about each principal axis and each axis of the model's own frame
    (CAD frames are usually aligned with the symmetry axes; a few small features can tilt the
    principal axes off them) through the centroid, every ``step_deg``, alone and after a half
    turn about another of those axes; a candidate is a symmetry when 98% of the surface samples
    it moves land within ``tolerance`` x the diameter of the surface. A symmetry off the grid
    (an octagon's eighth turn) passes the test at the grid's turns beside it (40 and 50
    degrees), so each one found is registered onto the surface (rotation only) and kept where
    that lands: else a pose right to the degree is scored 5 degrees off. One snapped to the end
    of its search range leads to one found already, and one that is no whole fraction (up to a
    twelfth) of a turn is a near fit within the tolerance, not an element of the part's
    symmetry group (a 6.6 degree turn of tless_obj_30): neither is kept. An axis every turn
    about which passes is a continuous symmetry, discretised as BOP's toolkit does it
    (``ceil(pi / max_sym_disc_step)`` turns: no surface point lies farther than
    ``max_sym_disc_step`` x the diameter from a turn's; 1.1 degree steps at its 0.01). The
    surface is sampled densely (its spacing well under the tolerance) and probed with other
    samples, so sampling noise does not hide a symmetry.
    """
    from scipy.spatial import cKDTree

    if triangles is not None:
        from telepick.objectdb.files import sample_surface

        points = sample_surface(vertices, triangles, count=40000, seed=7)[0]
        probe_all = sample_surface(vertices, triangles, count=1500, seed=11)[0]
    else:
        points = np.asarray(vertices, dtype=np.float64)
        probe_all = points[np.random.default_rng(0).permutation(len(points))[:1500]]
    centre = points.mean(axis=0)
    local = points - centre
    _, principal = np.linalg.eigh(local.T @ local)
    axes = [principal[:, i] for i in range(3)] + list(np.eye(3))
    diameter = float(np.linalg.norm(points.max(axis=0) - points.min(axis=0)))
    tree = cKDTree(local)
    probe = probe_all - centre
    quick = probe[:200]
    limit = tolerance * diameter

    def about(axis: np.ndarray, angle: float) -> np.ndarray:
        k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
        return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k

    def symmetric(rotation: np.ndarray) -> bool:
        d, _ = tree.query(quick @ rotation.T, distance_upper_bound=4 * limit)
        if np.quantile(np.minimum(d, 1.0), 0.9) > 2 * limit:
            return False
        d, _ = tree.query(probe @ rotation.T, distance_upper_bound=2 * limit)
        return bool(np.quantile(np.minimum(d, 1.0), 0.98) < limit)

    def spread(rotation: np.ndarray, samples: np.ndarray) -> float:
        return float(tree.query(samples @ rotation.T)[0].mean())

    def whole(rotation: np.ndarray) -> bool:  # j / m of a turn, m up to 12 (within a degree)
        turns = rotation_angle_deg(rotation) / 360
        return any(abs(turns * m - round(turns * m)) < m / 360 for m in range(1, 13))

    steps = np.radians(np.arange(step_deg, 360, step_deg))
    axis = next((a for a in axes if all(symmetric(about(a, t)) for t in steps)), None)
    count = int(np.ceil(np.pi / max_sym_disc_step))
    circle = [about(axis, 2 * np.pi * k / count) for k in range(count)] if axis is not None else [np.eye(3)]
    found = list(circle)

    def known(rotation: np.ndarray) -> bool:  # within 3 degrees of one found
        return bool(np.any(np.einsum("ij,kij->k", rotation, np.asarray(found)) > 1 + 2 * np.cos(np.radians(3))))

    reach = 0.6 * step_deg  # past half a step: a symmetry midway between two candidates is inside both ranges
    coarse, fine = np.radians(np.arange(-reach, reach + 1e-9, 0.5)), np.radians(np.arange(-0.5, 0.51, 0.1))
    for flip in [np.eye(3)] + [about(a, np.pi) for a in axes]:
        for a, t in itertools.product(axes, steps):
            candidate = about(a, t) @ flip
            if known(candidate) or not symmetric(candidate):
                continue
            # Where it fits best (at an end of the range, it leads to one found already).
            best = int(np.argmin([spread(about(a, t + n) @ flip, quick) for n in coarse]))
            angle = t + coarse[best] + min(fine, key=lambda n: spread(about(a, t + coarse[best] + n) @ flip, probe))
            rotation = about(a, angle) @ flip
            if 0 < best < len(coarse) - 1 and whole(rotation) and not known(rotation) and symmetric(rotation):
                found += [turn @ rotation for turn in circle]  # a cylinder's flip comes with all its turns
    out = np.tile(np.eye(4), (len(found), 1, 1))
    for i, rotation in enumerate(found):
        out[i, :3, :3] = rotation
        out[i, :3, 3] = centre - rotation @ centre
    return out


def mssd(vertices: np.ndarray, estimate: np.ndarray, truth: np.ndarray, syms: np.ndarray | None = None) -> float:
    """BOP's MSSD: the largest vertex displacement between the poses, least over symmetries."""
    a = vertices @ estimate[:3, :3].T + estimate[:3, 3]
    best = np.inf
    for s in np.eye(4)[None] if syms is None else syms:
        t = truth @ s
        b = vertices @ t[:3, :3].T + t[:3, 3]
        best = min(best, float(np.max(np.linalg.norm(a - b, axis=1))))
    return best


def _closest_symmetric(estimate: np.ndarray, truth: np.ndarray, vertices: np.ndarray, syms: np.ndarray | None) -> np.ndarray:
    """The symmetric equivalent of ``truth`` nearest ``estimate`` (for the pose errors)."""
    if syms is None:
        return truth
    return min((truth @ s for s in syms), key=lambda t: mssd(vertices, estimate, t))


def symmetric_errors(
    estimate: np.ndarray, truth: np.ndarray, vertices: np.ndarray, syms: np.ndarray | None
) -> tuple[float, float]:
    """``estimate``'s translation (m) and rotation (degrees) errors from the nearest of the
    part's symmetric poses to ``truth`` (:func:`_closest_symmetric`)."""
    nearest = _closest_symmetric(estimate, truth, vertices, syms)
    translation = float(np.linalg.norm(estimate[:3, 3] - nearest[:3, 3]))
    return translation, rotation_angle_deg(estimate[:3, :3].T @ nearest[:3, :3])


def score(scene: TwinScene, detections: list[tuple[str, np.ndarray]], meshes: dict[str, np.ndarray],
          syms: dict[str, np.ndarray] | None = None) -> dict:
    """Greedy one-to-one matching of detections to truth by (symmetry-aware) MSSD < 0.1 diameter."""
    syms = syms or {}
    used: set[int] = set()
    attributed: list[tuple[int, bool]] = []
    correct, errors = 0, []
    for name, pose in detections:
        vertices = meshes[name]
        diameter = float(np.linalg.norm(vertices.max(axis=0) - vertices.min(axis=0)))
        best, best_i = np.inf, -1
        for i, obj in enumerate(scene.objects):
            if obj.name == name and i not in used:
                d = mssd(vertices, pose, obj.world_from_object, syms.get(name))
                if d < best:
                    best, best_i = d, i
        if best_i >= 0 and best < 0.1 * diameter:
            used.add(best_i)
            correct += 1
            errors.append(symmetric_errors(pose, scene.objects[best_i].world_from_object, vertices, syms.get(name)))
            attributed.append((best_i, True))
        elif scene.objects:  # a false detection counts against the object nearest it
            near = min(range(len(scene.objects)), key=lambda i: float(
                np.linalg.norm(scene.objects[i].world_from_object[:3, 3] - pose[:3, 3])))
            attributed.append((near, False))
    occlusion = [float(o.occlusion) for o in scene.objects]
    return {"truth": len(scene.objects), "detections": len(detections), "correct": correct, "errors": errors,
            "found": [i in used for i in range(len(scene.objects))], "occlusion": occlusion,
            "attributed": attributed}


OCCLUSION_BUCKETS = ((0.0, 0.1), (0.1, 0.3), (0.3, 0.5), (0.5, 1.01))


def occlusion_table(results: list[dict]) -> dict[str, dict]:
    """Recall and precision per occlusion bucket of scored scenes (a detection is counted in the
    bucket of the object it matched, a false one in that of the object nearest it)."""
    out = {}
    for low, high in OCCLUSION_BUCKETS:
        truth = found = detections = correct = 0
        for r in results:
            inside = [low <= o < high for o in r["occlusion"]]
            truth += sum(inside)
            found += sum(f for f, i in zip(r["found"], inside, strict=True) if i)
            for index, ok in r["attributed"]:
                if inside[index]:
                    detections += 1
                    correct += ok
        out[f"{int(low * 100)}-{min(int(high * 100), 100)}%"] = {
            "objects": truth, "recall": found / truth if truth else None,
            "detections": detections, "precision": correct / detections if detections else None,
        }
    return out


def baseline_detect(scene: TwinScene, templates: dict[str, tuple[np.ndarray, np.ndarray]], *, voxel_m: float = 0.004,
                    max_instances: int = 2) -> list[tuple[str, np.ndarray]]:
    """Open3D FPFH + RANSAC (feature matching) + point-to-plane ICP, instances found one by one."""
    import open3d as o3d

    # Its C++ warnings ("too few correspondences") go to stdout, into --json's output.
    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
    reg = o3d.pipelines.registration

    def prepared(points: np.ndarray, normals: np.ndarray) -> tuple:
        cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
        cloud.normals = o3d.utility.Vector3dVector(normals)
        feature = reg.compute_fpfh_feature(cloud, o3d.geometry.KDTreeSearchParamHybrid(radius=5 * voxel_m, max_nn=100))
        return cloud, feature

    down = downsample(scene.points, voxel_m, normals=scene.normals)
    found: list[tuple[str, np.ndarray]] = []
    for name, (points, normals) in templates.items():
        t = downsample(points, voxel_m, normals=normals)
        source, source_f = prepared(t.points, t.normals)
        remaining = np.ones(len(down), dtype=bool)
        for _ in range(max_instances):
            target, target_f = prepared(down.points[remaining], down.normals[remaining])
            result = reg.registration_ransac_based_on_feature_mutual_filter(
                source, target, source_f, target_f, True, 1.5 * voxel_m,
                reg.TransformationEstimationPointToPoint(False), 3,
                [reg.CorrespondenceCheckerBasedOnEdgeLength(0.9), reg.CorrespondenceCheckerBasedOnDistance(1.5 * voxel_m)],
                reg.RANSACConvergenceCriteria(100000, 0.999),
            ) if hasattr(reg, "registration_ransac_based_on_feature_mutual_filter") else reg.registration_ransac_based_on_feature_matching(
                source, target, source_f, target_f, True, 1.5 * voxel_m,
                reg.TransformationEstimationPointToPoint(False), 3,
                [reg.CorrespondenceCheckerBasedOnEdgeLength(0.9), reg.CorrespondenceCheckerBasedOnDistance(1.5 * voxel_m)],
                reg.RANSACConvergenceCriteria(100000, 0.999),
            )  # fmt: skip
            icp = reg.registration_icp(source, target, voxel_m, result.transformation, reg.TransformationEstimationPointToPlane())
            if icp.fitness < 0.15:
                break
            found.append((name, np.asarray(icp.transformation)))
            moved = np.asarray(source.transform(icp.transformation).points)
            source.transform(np.linalg.inv(icp.transformation))
            from scipy.spatial import cKDTree

            close = cKDTree(moved).query(down.points, distance_upper_bound=2 * voxel_m)[0] < np.inf
            remaining &= ~close
    return found


@functools.cache
def _shipped_model(name: str) -> LoadedModel:
    """A shipped part's template file, read once per process (its points and its mesh)."""
    return load_model(asset_path(object_catalogue()[name]))


def _templates(names: list[str]) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    return {name: (_shipped_model(name).points, _shipped_model(name).normals) for name in names}


def _shipped_mesh(name: str) -> tuple[np.ndarray, np.ndarray] | None:
    """A shipped part's mesh (vertices, triangles), as its template's file holds it."""
    return _shipped_model(name).mesh


SCALE_OUT_REPEATS = 3
SCALE_OUT_WORKERS = 1  # threads per scale-out instance: one instance per core


def bench_scene(kind: str, seed: int, *, meshes: dict[str, tuple[np.ndarray, np.ndarray]] | None = None) -> TwinScene:
    """The bench's scene ``seed`` of a kind: a single view or a fused scan of 3-8 shipped parts
    (3-6 of the five ``meshes`` when given) seen from 35-65 deg, or a cluttered view, 4-7 (4-6)
    of them packed and seen from 25-35 deg: 0-60% occlusion (scenes.py)."""
    shipped = meshes is None
    if kind == "cluttered":
        objects = 4 + seed % (4 if shipped else 3)
        return make_scene(seed=seed, objects=objects, kind="view", elevation_deg=25.0 + 5.0 * (seed % 3),
                          clutter=True, meshes=meshes)  # fmt: skip
    objects = 3 + seed % (6 if shipped else 4)
    return make_scene(seed=seed, objects=objects, kind=kind, elevation_deg=35.0 + 10.0 * (seed % 4), meshes=meshes)


def _detect_share(args: tuple) -> float:
    """One worker's share of a request: prepare and detect its templates (for --instances);
    the CPU time it took."""
    start = time.process_time()
    points, colours, normals, names = args
    templates = _templates(sorted(set(names)))
    config = DetectionConfig(workers=SCALE_OUT_WORKERS).for_parts(part_diameter(p) for p, _ in templates.values())
    detector = Detector(config)
    scene = detector.prepare_scene(points, colours=colours, normals=normals)
    prepared = [detector.prepare_template(n, *templates[n][:1], normals=templates[n][1], mesh=_shipped_mesh(n)) for n in names]
    detector.detect(scene, prepared)
    return time.process_time() - start


def run_bench(
    *, as_json: bool = False, scenes: int = 4, instances: int = 1, baseline: bool = True, unseen: int = 0,
    parts: Sequence[Path | str] = (), parts_scale: float | None = None,
) -> int:
    """The bench (module doc); ``parts``: mesh files the unseen scenes are made of instead of
    made-up parts (``unseen`` of each kind; read first, so that a bad file fails at once)."""
    pool = read_parts(parts, scale=parts_scale) if parts else None
    catalogue = object_catalogue()
    rows: dict[str, dict] = {}
    table1: list[dict] = []
    all_templates = _templates(sorted(catalogue))
    # The request's resolution from every shipped part (7-15 cm: voxel_m), so one preparation serves all scenes.
    detector = Detector(DetectionConfig().for_parts(part_diameter(p) for p, _ in all_templates.values()))
    # What only the twin's scenes use: none of it with --scenes 0 (only the scale-out or the unseen scenes).
    shipped = {name: read_mesh(asset_path(path)) for name, path in catalogue.items()} if scenes else {}
    meshes = {name: mesh[0] for name, mesh in shipped.items()}
    syms = {name: symmetries(*mesh) for name, mesh in shipped.items()}
    prepared_all = {
        n: detector.prepare_template(n, p, normals=q, mesh=_shipped_mesh(n)) for n, (p, q) in all_templates.items()
    } if scenes else {}  # fmt: skip
    scored: dict[str, list[dict]] = {}
    for kind in ("view", "fused", "cluttered"):
        for seed in range(scenes):
            scene = bench_scene(kind, seed)
            names = sorted({o.name for o in scene.objects})
            start = time.perf_counter()
            prepared = detector.prepare_scene(scene.points, colours=scene.colours, normals=scene.normals)
            found = detector.detect(prepared, [prepared_all[n] for n in names])
            ours_s = time.perf_counter() - start
            result = score(scene, [(f.name, f.scene_from_model) for f in found], meshes, syms)
            _add(rows, f"ours/{kind}", result, ours_s, len(scene.points))
            scored.setdefault("ours", []).append(result)
            if baseline:
                start = time.perf_counter()
                base = baseline_detect(scene, {n: all_templates[n] for n in names})
                result = score(scene, base, meshes, syms)
                _add(rows, f"fpfh_ransac_icp/{kind}", result, time.perf_counter() - start, len(scene.points))
                scored.setdefault("fpfh_ransac_icp", []).append(result)
            if seed == 0 and kind != "cluttered":
                down = downsample(scene.points, detector.config.voxel_m)
                name = names[0]
                t = downsample(all_templates[name][0], detector.config.voxel_m)
                table1.append({
                    "scene": kind,
                    "model": name,
                    "model_points": len(t.points),
                    "scene_points": len(down.points),
                    "model_harris3d": len(prepared_all[name].keypoints),
                    "scene_harris3d": len(prepared.keypoints),
                    "model_iss": len(iss_keypoints(t.points, salient_radius_m=0.012, non_max_radius_m=0.008)),
                    "scene_iss": len(iss_keypoints(down.points, salient_radius_m=0.012, non_max_radius_m=0.008)),
                })  # fmt: skip
    summary = {key: _summary(value) for key, value in rows.items()}
    out: dict = {"methods": summary, "table1": table1,
                 "occlusion": {method: occlusion_table(results) for method, results in scored.items()}}
    if instances > 1:
        scene = make_scene(seed=0, objects=5, kind="view")
        names = sorted(catalogue) + sorted(catalogue)[:2]  # a 10-template request
        costs = {name: detector.template_cost(all_templates[name][0]) for name in set(names)}
        # Alternating runs of one and of N instances, the median of each: one run of each
        # varied 1.1-2.2x on this shared machine. The CPU figure is what the split itself
        # allows (one instance's CPU time over the longest share's): a neighbour's load on a
        # shared machine moves it far less than the wall clock.
        runs: dict[int, list[float]] = {1: [], instances: []}
        cpu: dict[int, list[float]] = {1: [], instances: []}
        for _ in range(SCALE_OUT_REPEATS):
            for n in (1, instances):
                # Shared as the service shares a request (by cost; see sharing.deal).
                shares = [s for s in deal(names, [f"{i:03d}" for i in range(n)], costs).values() if s]
                start = time.perf_counter()
                with ProcessPoolExecutor(n) as processes:
                    used = list(processes.map(_detect_share, [(scene.points, scene.colours, scene.normals, s) for s in shares]))
                runs[n].append(time.perf_counter() - start)
                cpu[n].append(max(used))
        timings = {n: float(np.median(t)) for n, t in runs.items()}
        cpu_s = {n: float(np.median(t)) for n, t in cpu.items()}
        out["scale_out"] = {"templates": len(names), "seconds": timings, "speed_up": timings[1] / timings[instances],
                            "workers_per_instance": SCALE_OUT_WORKERS, "runs": runs, "cpu_seconds": cpu_s, "cpu_speed_up": cpu_s[1] / cpu_s[instances],
                            "shares": [sorted(s) for s in deal(names, [f"{i:03d}" for i in range(instances)], costs).values()]}
    if unseen:
        out["unseen"] = _unseen(unseen, baseline, pool) | ({"parts": sorted(pool)} if pool else {})
    if as_json:
        print(json.dumps(out, indent=1))
        return 0
    if summary:  # (--scenes 0: only the scale-out or the unseen scenes)
        _print_methods(summary)
        print("Table 1 (keypoints): scene model | model pts scene pts | Harris-3D model scene | ISS model scene")
        for r in table1:
            print(f"  {r['scene']:<6} {r['model']:<14} | {r['model_points']:>6} {r['scene_points']:>7} | "
                  f"{r['model_harris3d']:>6} {r['scene_harris3d']:>6} | {r['model_iss']:>6} {r['scene_iss']:>6}")
        print("Occlusion (every scene): method bucket | objects recall | detections precision")
        _print_occlusion(out["occlusion"])
    if "scale_out" in out:
        print(f"scale-out: {out['scale_out']}")
    if "unseen" in out:
        which = f"the given parts ({', '.join(out['unseen']['parts'])})" if pool else "unseen parts"
        print(f"Scenes of {which} (telepick detect on PLY files, up to {PARTS_PER_SCENE} templates per scene):")
        _print_methods(out["unseen"]["methods"])
        cached = {k: s["seconds_per_scene_cached"] for k, s in out["unseen"]["methods"].items() if "seconds_per_scene_cached" in s}
        print("  s/scene with the templates cached (the CLI's later runs): "
              + ", ".join(f"{k.split('/')[-1]} {v:.2f}" for k, v in cached.items()))
        _print_occlusion(out["unseen"]["occlusion"])
    return 0


def _print_methods(summary: dict[str, dict]) -> None:
    print(f"{'method/scenes':<26} {'recall':>7} {'precision':>9} {'t_err mm':>9} {'r_err deg':>9} {'r_median':>8} "
          f"{'s/scene':>8} {'points':>8}")
    for key, s in summary.items():
        print(f"{key:<26} {s['recall']:>7.3f} {s['precision']:>9.3f} {s['translation_error_mm']:>9.2f} "
              f"{s['rotation_error_deg']:>9.2f} {s['rotation_error_median_deg']:>8.2f} {s['seconds_per_scene']:>8.2f} "
              f"{s['mean_points']:>8.0f}")


def _print_occlusion(occlusion: dict[str, dict]) -> None:
    for method, table in occlusion.items():
        for bucket, r in table.items():
            recall = "-" if r["recall"] is None else f"{r['recall']:.3f}"
            precision = "-" if r["precision"] is None else f"{r['precision']:.3f}"
            print(f"  {method:<16} {bucket:>8} | {r['objects']:>4} {recall:>6} | {r['detections']:>4} {precision:>6}")


UNSEEN_SEED = 7000  # the parts' seeds: apart from the scenes' own


PARTS_PER_SCENE = 5
PART_RANGE_M = (0.01, 0.3)  # what the twin's table and sensor take (its scenes crop 25 cm above the table)


def unseen_scene(
    kind: str, seed: int, folder: Path | str, *, cache: TemplateCache | None = None,
    pool: Mapping[str, tuple[np.ndarray, np.ndarray]] | None = None,
) -> tuple[TwinScene, dict, dict[str, str], dict]:
    """One scene of parts the detector has not been tuned on, detected from files (``kind``:
    view, fused or cluttered, as the twin's): ``(scene, parts, part files, the JSON of
    detect_files)``. The five parts (name -> vertices, triangles) are made up by the seed, or
    drawn by it from ``pool`` (the user's meshes: :func:`read_parts`; all of them when fewer);
    they are written to PLY meshes and the scene to a PLY of points and colours (no normals) in
    ``folder`` (:func:`_scene_file`); ``cache``: detect_files' template cache (None: the
    templates are prepared and not kept)."""
    import open3d as o3d

    if pool is None:
        parts = unseen_parts(UNSEEN_SEED + seed, count=PARTS_PER_SCENE)
    else:
        names = sorted(pool)
        drawn = np.random.default_rng(UNSEEN_SEED + seed).choice(len(names), min(PARTS_PER_SCENE, len(names)), replace=False)
        parts = {names[i]: pool[names[i]] for i in sorted(drawn)}
    files = write_parts(parts, folder)
    scene = bench_scene(kind, seed, meshes=parts)
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(scene.points))
    cloud.colors = o3d.utility.Vector3dVector(scene.colours / 255.0)
    scene_file = _scene_file(folder, kind, seed)
    o3d.io.write_point_cloud(scene_file, cloud)
    return scene, parts, files, detect_files(scene_file, sorted(files.items()), cache=cache)


def read_parts(files: Sequence[Path | str], *, scale: float | None = None) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """The user's meshes (PLY/STL/OBJ) for scenes of them: file stem -> (vertices in metres,
    triangles), each file's frame kept (a detection's pose is of the file as given). ``scale``:
    metres per file unit; None infers it as ``telepick detect`` does (:func:`file_scale`:
    millimetres when a part is over 5 units across). InputError for a file that cannot be read,
    holds no triangles (a cloud: the twin renders meshes), or shares its stem with another."""
    if not files:
        raise InputError("give at least one part's mesh")
    meshes: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    for file in files:
        name = Path(file).stem
        if name in meshes:
            raise InputError(f"two parts are named {name!r} (the files' stems name them): rename one")
        mesh = load_model(file, sample_count=1).mesh
        if mesh is None:
            raise InputError(f"{file} holds no triangles: scenes are rendered from meshes (PLY/STL/OBJ)")
        if not np.isfinite(mesh[0]).all():
            raise InputError(f"{file} holds non-finite vertices")
        meshes[name] = (np.asarray(mesh[0], dtype=np.float64), np.asarray(mesh[1], dtype=np.int32))
    if scale is None:
        scale = file_scale([np.ptp(v, axis=0) for v, _ in meshes.values()])
    elif scale <= 0:
        raise InputError(f"scale must be positive, got {scale}")
    for name, (vertices, _) in meshes.items():
        across = part_diameter(vertices) * scale
        if not PART_RANGE_M[0] <= across <= PART_RANGE_M[1]:
            raise InputError(
                f"part {name!r} is {across:.3g} m across at {scale:g} m per unit: the twin's table takes parts of "
                f"{PART_RANGE_M[0]:g}-{PART_RANGE_M[1]:g} m (files in other units: --parts-scale)"
            )
    return {name: (v * scale, t) for name, (v, t) in meshes.items()}


def write_parts(parts: dict[str, tuple[np.ndarray, np.ndarray]], folder: Path | str) -> dict[str, str]:
    """Each part (name -> vertices, triangles) written to ``folder/NAME.ply``: name -> file."""
    import open3d as o3d

    files = {}
    for name, (vertices, triangles) in parts.items():
        files[name] = f"{folder}/{name}.ply"
        mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(vertices), o3d.utility.Vector3iVector(triangles))
        o3d.io.write_triangle_mesh(files[name], mesh)
    return files


def _scene_file(folder: Path | str, kind: str, seed: int) -> str:
    return f"{folder}/scene_{kind}_{seed}.ply"


def _unseen(scenes: int, baseline: bool, pool: Mapping[str, tuple[np.ndarray, np.ndarray]] | None = None) -> dict:
    """Recall, precision, errors and ``telepick detect``'s time on scenes of made-up parts (of
    ``pool``'s when given: :func:`unseen_scene`)."""
    import tempfile

    rows: dict[str, dict] = {}
    scored: dict[str, list[dict]] = {}
    with tempfile.TemporaryDirectory(prefix="telepick-unseen-") as tmp:
        # As the CLI runs: its template cache is on by default, so only its first run on a
        # set of templates prepares them (timed both ways; the second run must find the same).
        cache = TemplateCache(Path(tmp) / "templates")
        part_syms: dict[str, np.ndarray] = {}  # a seed's scenes of each kind hold the same parts
        for kind in ("view", "fused", "cluttered"):
            for seed in range(scenes):
                scene, parts, files, answer = unseen_scene(kind, seed, tmp, cache=cache, pool=pool)
                again = detect_files(_scene_file(tmp, kind, seed), sorted(files.items()), cache=cache)
                if [(d["name"], d["pose"]) for d in again["detections"]] != [(d["name"], d["pose"]) for d in answer["detections"]]:
                    log.warning("unseen %s %d: the cached templates found other poses than the prepared ones", kind, seed)
                found = [(d["name"], np.asarray(d["pose"])) for d in answer["detections"]]
                vertices = {name: v for name, (v, _) in parts.items()}
                for name, (v, t) in parts.items():
                    if name not in part_syms:
                        part_syms[name] = symmetries(v, t)
                syms = {name: part_syms[name] for name in parts}
                result = score(scene, found, vertices, syms)
                _add(rows, f"ours/unseen_{kind}", result, answer["time_s"], len(scene.points), cached=again["time_s"])
                scored.setdefault("ours", []).append(result)
                if baseline:
                    models = {name: load_model(file) for name, file in sorted(files.items())}
                    templates = {name: (m.points, m.normals) for name, m in models.items()}
                    start = time.perf_counter()
                    result = score(scene, baseline_detect(scene, templates), vertices, syms)
                    _add(rows, f"fpfh_ransac_icp/unseen_{kind}", result, time.perf_counter() - start, len(scene.points))
                    scored.setdefault("fpfh_ransac_icp", []).append(result)
    return {"methods": {key: _summary(value) for key, value in rows.items()},
            "occlusion": {method: occlusion_table(results) for method, results in scored.items()}}


def _add(rows: dict, key: str, result: dict, seconds: float, points: int, *, cached: float | None = None) -> None:
    row = rows.setdefault(key, {"truth": 0, "detections": 0, "correct": 0, "errors": [], "seconds": [], "points": []})
    for k in ("truth", "detections", "correct"):
        row[k] += result[k]
    row["errors"].extend(result["errors"])
    row["seconds"].append(seconds)
    row["points"].append(points)
    if cached is not None:
        row.setdefault("cached_seconds", []).append(cached)


def _summary(row: dict) -> dict:
    errors = np.array(row["errors"]) if row["errors"] else np.full((1, 2), np.nan)
    cached = {"seconds_per_scene_cached": float(np.mean(row["cached_seconds"]))} if "cached_seconds" in row else {}
    return {
        "recall": row["correct"] / max(row["truth"], 1),
        "precision": row["correct"] / max(row["detections"], 1),
        "translation_error_mm": float(errors[:, 0].mean() * 1000),
        "rotation_error_deg": float(errors[:, 1].mean()),
        # A few near-symmetric parts turned by what the noise cannot tell apart carry the mean.
        "translation_error_median_mm": float(np.median(errors[:, 0]) * 1000),
        "rotation_error_median_deg": float(np.median(errors[:, 1])),
        "seconds_per_scene": float(np.mean(row["seconds"])),
        "mean_points": float(np.mean(row["points"])),
        "scenes": len(row["seconds"]),
    } | cached
