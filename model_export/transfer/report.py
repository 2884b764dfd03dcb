"""Figures of a transfer run from its per-scene and per-frame records, as JSON rows and
markdown tables."""

from __future__ import annotations

from collections import Counter, defaultdict
from collections.abc import Iterable

import numpy as np

from model_export.labels.grasps import CAUSES
from model_export.transfer.synthetic import FALLBACK_TRIES
from service.predictor import LOW_CONFIDENCE_SCORE, UNSEEN_OBJECT_WARNING

NO_GRASP = "no_grasp"
FAILURE_CAUSES = (*CAUSES, NO_GRASP)
#: A scene's objects are "mostly unseen" below this share of their pixels with depth.
COVERAGE_SPLIT = 0.5


def _mean(values: Iterable[float]) -> float | None:
    arr = np.asarray(list(values), np.float64)
    return float(arr.mean()) if arr.size else None


def _median(values: Iterable[float]) -> float | None:
    arr = np.asarray(list(values), np.float64)
    return float(np.median(arr)) if arr.size else None


def synthetic_row(records: list[dict]) -> dict:
    """Top-1 and within-3 success, the top-1 approach error and failures by cause."""
    top1 = [bool(r["success"][0]) if r["num_grasps"] else False for r in records]
    within = [any(r["success"][:FALLBACK_TRIES]) for r in records]
    causes: Counter[str] = Counter()
    near_edge_seal = 0
    on_object = [r for r in records if r["num_grasps"] and r["instance"][0] >= 0]
    for r in records:
        if not r["num_grasps"]:
            causes[NO_GRASP] += 1
        elif not r["success"][0]:
            causes[r["causes"][0]] += 1
            near_edge_seal += int(r["causes"][0] == "seal" and r["near_edge"][0])
    angles = [r["angle_error_deg"][0] for r in on_object if r["angle_error_deg"][0] is not None]
    grasps = sum(r["num_grasps"] for r in records)
    background = sum(c == "background" for r in records for c in r["causes"])
    return {
        "scenes": len(records),
        "top1_success": _mean(top1),
        f"success_within_{FALLBACK_TRIES}": _mean(within),
        "top1_angle_error_deg_median": _median(angles),
        "top1_angle_error_deg_mean": _mean(angles),
        "top1_seal_mean": _mean(r["seal"][0] for r in on_object),
        "top1_wrench_mean": _mean(r["wrench"][0] for r in on_object),
        "top1_failures": {c: int(causes.get(c, 0)) for c in FAILURE_CAUSES},
        "top1_seal_failures_near_edge": near_edge_seal,
        "top5_background_fraction": background / grasps if grasps else None,
        "mean_total_ms": _mean(r["total_ms"] for r in records),
    }


def synthetic_rows(records: list[dict]) -> list[dict]:
    """One row per (sensor, kind, policy), kinds then "all"."""
    groups: dict[tuple[str, str, str], list[dict]] = defaultdict(list)
    for r in records:
        groups[(r["sensor"], r["kind"], r["policy"])].append(r)
        groups[(r["sensor"], "all", r["policy"])].append(r)
    order = {"single": 0, "clutter": 1, "all": 2}
    keys = sorted(groups, key=lambda k: (k[0], order.get(k[1], 3), k[2]))
    return [{"sensor": s, "kind": k, "policy": p, **synthetic_row(groups[(s, k, p)])}
            for s, k, p in keys]


def breakdown_rows(records: list[dict]) -> list[dict]:
    """Per (sensor, kind, policy): top-1 and within-3 success split two ways, to show
    where the failures are. By the answer's own confidence: its best score at or above
    the service's low-confidence threshold (``service.predictor.LOW_CONFIDENCE_SCORE``,
    under which the answer warns the cell to re-image or ask for help) and no warning
    that the sensor read little of the best grasp's object, or not; and, for
    single objects, by how much of the object the sensor read (``depth_coverage`` at or
    above ``COVERAGE_SPLIT``, or below)."""
    groups: dict[tuple[str, str, str, str], list[dict]] = defaultdict(list)
    for r in records:
        key = (r["sensor"], r["kind"], r["policy"])
        confident = (bool(r["num_grasps"]) and r["scores"][0] >= LOW_CONFIDENCE_SCORE
                     and not any(w.startswith(UNSEEN_OBJECT_WARNING)
                                 for w in r.get("warnings", ())))
        groups[(*key, "confident" if confident else "warned")].append(r)
        if r["kind"] == "single" and r.get("depth_coverage") is not None:
            seen = r["depth_coverage"] >= COVERAGE_SPLIT
            groups[(*key, "seen" if seen else "mostly unseen")].append(r)
    totals = Counter((r["sensor"], r["kind"], r["policy"]) for r in records)
    order = {"confident": 0, "warned": 1, "seen": 2, "mostly unseen": 3}
    rows = []
    for key in sorted(groups, key=lambda k: (k[0], k[1] != "single", k[2], order[k[3]])):
        part = groups[key]
        row = synthetic_row(part)
        rows.append({"sensor": key[0], "kind": key[1], "policy": key[2], "part": key[3],
                     "scenes": len(part), "share": len(part) / totals[key[:3]],
                     "top1_success": row["top1_success"],
                     f"success_within_{FALLBACK_TRIES}": row[f"success_within_{FALLBACK_TRIES}"]})
    return rows


def per_object_rows(records: list[dict]) -> list[dict]:
    """Top-1 success of single-object scenes per object, sensor and policy."""
    groups: dict[tuple[str, str, str], list[bool]] = defaultdict(list)
    for r in records:
        if r["kind"] == "single":
            groups[(r["sensor"], r["objects"][0], r["policy"])].append(
                bool(r["num_grasps"]) and bool(r["success"][0]))
    return [{"sensor": s, "object": o, "policy": p, "scenes": len(v),
             "top1_success": _mean(v)} for (s, o, p), v in sorted(groups.items())]


def real_rows(records: list[dict]) -> list[dict]:
    """Per policy: top-1 on an object, and top-5 grasps off the objects."""
    groups: dict[str, list[dict]] = defaultdict(list)
    for r in records:
        groups[r["policy"]].append(r)
    rows = []
    for policy, rs in sorted(groups.items()):
        grasps = sum(r["num_grasps"] for r in rs)
        rows.append({
            "policy": policy,
            "frames": len(rs),
            "top1_on_object": _mean(bool(r["on_object"][:1] == [True]) for r in rs),
            "frames_with_top5_off_object": sum(r["top5_off_object"] > 0 for r in rs),
            "top5_off_object_fraction": (sum(r["top5_off_object"] for r in rs) / grasps
                                         if grasps else None),
        })
    return rows


def _pct(value: float | None) -> str:
    return "–" if value is None else f"{100 * value:.1f} %"


def _num(value: float | None, fmt: str = "{:.1f}") -> str:
    return "–" if value is None else fmt.format(value)


def synthetic_table(rows: list[dict]) -> str:
    head = ("| sensor | kind | policy | scenes | top-1 | within 3 | approach error, median ° "
            "| top-1 failures: background | seal (near an edge) | wrench | collision "
            "| no grasp | top-5 grasps on the background |")
    lines = [head, "|---" * 13 + "|"]
    for r in rows:
        f = r["top1_failures"]
        lines.append(
            f"| {r['sensor']} | {r['kind']} | {r['policy']} | {r['scenes']} "
            f"| {_pct(r['top1_success'])} | {_pct(r[f'success_within_{FALLBACK_TRIES}'])} "
            f"| {_num(r['top1_angle_error_deg_median'])} | {f['background']} "
            f"| {f['seal']} ({r['top1_seal_failures_near_edge']}) | {f['wrench']} "
            f"| {f['collision']} | {f[NO_GRASP]} | {_pct(r['top5_background_fraction'])} |")
    return "\n".join(lines)


def real_table(rows: list[dict]) -> str:
    lines = ["| policy | frames | top-1 on an object | frames with a top-5 grasp off the "
             "objects | top-5 grasps off the objects |", "|---" * 5 + "|"]
    for r in rows:
        lines.append(f"| {r['policy']} | {r['frames']} | {_pct(r['top1_on_object'])} "
                     f"| {r['frames_with_top5_off_object']} "
                     f"| {_pct(r['top5_off_object_fraction'])} |")
    return "\n".join(lines)


def real_frame_table(records: list[dict]) -> str:
    policies = sorted({r["policy"] for r in records})
    frames: dict[str, dict[str, dict]] = defaultdict(dict)
    for r in records:
        frames[r["frame"]][r["policy"]] = r
    head = "| frame | extrinsics | mask | " + " | ".join(
        f"{p}: top-1 on object | {p}: top-5 off / returned | {p}: best score" for p in policies
    ) + " |"
    lines = [head, "|---" * (3 + 3 * len(policies)) + "|"]
    for name, by_policy in frames.items():
        first = next(iter(by_policy.values()))
        cells = [name, first["extrinsics"], first["mask_source"]]
        for p in policies:
            answer = by_policy.get(p)
            if answer is None:
                cells += ["–", "–", "–"]
                continue
            top1 = "yes" if answer["on_object"][:1] == [True] else "no"
            best = max(answer["scores"]) if answer["scores"] else None
            cells += [top1, f"{answer['top5_off_object']} / {answer['num_grasps']}",
                      _num(best, "{:.2f}")]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


PART_LABELS = {
    "confident": f"the answer does not warn (best score ≥ {LOW_CONFIDENCE_SCORE}, its "
                 "object read)",
    "warned": f"the answer warns (best score < {LOW_CONFIDENCE_SCORE}, no grasp, or the "
              "sensor read little of the object)",
    "seen": f"object's pixels with depth ≥ {100 * COVERAGE_SPLIT:.0f} %",
    "mostly unseen": f"object's pixels with depth < {100 * COVERAGE_SPLIT:.0f} %",
}


def breakdown_table(rows: list[dict]) -> str:
    lines = ["| sensor | kind | policy | scenes where | scenes (share) | top-1 | within 3 |",
             "|---" * 7 + "|"]
    lines += [f"| {r['sensor']} | {r['kind']} | {r['policy']} | {PART_LABELS[r['part']]} "
              f"| {r['scenes']} ({_pct(r['share'])}) | {_pct(r['top1_success'])} "
              f"| {_pct(r[f'success_within_{FALLBACK_TRIES}'])} |" for r in rows]
    return "\n".join(lines)


def object_table(rows: list[dict]) -> str:
    lines = ["| sensor | object | policy | single scenes | top-1 |", "|---" * 5 + "|"]
    lines += [f"| {r['sensor']} | {r['object']} | {r['policy']} | {r['scenes']} "
              f"| {_pct(r['top1_success'])} |" for r in rows]
    return "\n".join(lines)


def headline(report: dict, policy: str, sensor: str = "second") -> dict[str, str]:
    """The headline measures of one policy in a transfer report, formatted."""
    rows = {(r["sensor"], r["kind"], r["policy"]): r for r in report["synthetic_rows"]}
    real = {r["policy"]: r for r in report["real_rows"]}
    out: dict[str, str] = {}
    for kind, label in (("single", "single object"), ("clutter", "clutter")):
        r = rows.get((sensor, kind, policy))
        out[f"{label}, top-1 success"] = _pct(r["top1_success"]) if r else "–"
        out[f"{label}, success within {FALLBACK_TRIES}"] = (
            _pct(r[f"success_within_{FALLBACK_TRIES}"]) if r else "–")
    r = rows.get((sensor, "all", policy))
    out["approach error at the top-1 contact, median (mean)"] = (
        f"{_num(r['top1_angle_error_deg_median'])}° ({_num(r['top1_angle_error_deg_mean'])}°)"
        if r else "–")
    q = real.get(policy)
    if q:
        hits = round(q["top1_on_object"] * q["frames"]) if q["top1_on_object"] is not None else 0
        out[f"real frames, top-1 on an object ({q['frames']} frames)"] = (
            f"{_pct(q['top1_on_object'])} ({hits})")
        out["real frames with a top-5 grasp off the objects"] = (
            f"{q['frames_with_top5_off_object']} of {q['frames']}")
        out["real frames: top-5 grasps off the objects"] = _pct(q["top5_off_object_fraction"])
    return out


def comparison_table(before: dict, after: dict, policies: tuple[str, ...] = ("learned",
                                                                             "analytic"),
                     sensor: str = "second") -> str:
    """The headline measures before and after, per policy (two transfer reports)."""
    cells = {(p, which): headline(report, p, sensor)
             for p in policies for which, report in (("before", before), ("after", after))}
    measures = list(next(iter(cells.values())))
    head = "| measure | " + " | ".join(f"{p}, {w}" for p in policies
                                        for w in ("before", "after")) + " |"
    lines = [head, "|---" * (1 + 2 * len(policies)) + "|"]
    for m in measures:
        lines.append(f"| {m} | " + " | ".join(cells[(p, w)].get(m, "–") for p in policies
                                                for w in ("before", "after")) + " |")
    return "\n".join(lines)
