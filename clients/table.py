"""Plain-text tables of ranked grasps and loaded models, for terminals and logs."""

from __future__ import annotations

from collections.abc import Sequence

from clients.types import PredictResult
from service.schemas import ModelsResponse, ScoreResponse

#: Decimals of metres (millimetre resolution) and of unit vectors.
POSITION_DECIMALS = 3
DIRECTION_DECIMALS = 3
SCORE_DECIMALS = 3
PIXEL_DECIMALS = 1
COLUMN_GAP = "  "


def _vector(values: Sequence[float], decimals: int) -> str:
    # Adding 0.0 after rounding turns -0.0 into 0.0, so tiny negatives print as +0.000.
    return " ".join(f"{round(v, decimals) + 0.0:+.{decimals}f}" for v in values)


def format_columns(
    headers: Sequence[str], rows: Sequence[Sequence[str]], right_aligned: Sequence[bool]
) -> str:
    """Lay out ``rows`` under ``headers`` in columns as wide as their widest cell."""
    widths = [max([len(h), *(len(r[i]) for r in rows)]) for i, h in enumerate(headers)]

    def line(cells: Sequence[str]) -> str:
        parts = [
            c.rjust(w) if right else c.ljust(w)
            for c, w, right in zip(cells, widths, right_aligned, strict=True)
        ]
        return COLUMN_GAP.join(parts).rstrip()

    rule = COLUMN_GAP.join("-" * w for w in widths)
    return "\n".join([line(headers), rule, *(line(r) for r in rows)])


def format_grasp_table(result: PredictResult) -> str:
    """The ranked grasps as an aligned table, then a summary line and any warnings.

    Columns: rank, score, position (metres) and approach (unit vector) in the response
    frame, and the pixel [u, v] of the contact.
    """
    headers = ["rank", "score", f"position [m, {result.frame}]", "approach", "pixel (u, v)"]
    rows = [
        [
            str(g.rank),
            f"{g.score:.{SCORE_DECIMALS}f}",
            _vector(g.position, POSITION_DECIMALS),
            _vector(g.approach, DIRECTION_DECIMALS),
            " ".join(f"{p:.{PIXEL_DECIMALS}f}" for p in g.pixel),
        ]
        for g in result.grasps
    ]
    lines = (
        [format_columns(headers, rows, [True, True, False, False, False])]
        if rows
        else ["no grasps"]
    )
    total_ms = result.timings_ms.get("total")
    summary = (
        f"{len(result)} grasps in the {result.frame} frame; model {result.model.name} "
        f"{result.model.version}"
    )
    if result.policy:
        summary += f" ({result.policy})"
    if total_ms is not None:
        summary += f"; {total_ms:.1f} ms"
    summary += f"; request {result.request_id}"
    lines.append(summary)
    lines.extend(f"warning: {w}" for w in result.warnings)
    return "\n".join(lines)


def _number(value: float | None) -> str:
    return "-" if value is None else f"{value:.{SCORE_DECIMALS}f}"


def format_score_table(result: ScoreResponse) -> str:
    """One row per scored point: learned score, seal, wrench, quality, collision,
    instance, the contact's position and pixel, or why the point was not scored."""
    headers = ["#", "score", "seal", "wrench", "quality", "collision", "instance",
               f"position [m, {result.frame}]", "pixel (u, v)"]
    rows = []
    for s in result.scores:
        if not s.valid:
            rows.append([str(s.index), "-", "-", "-", "-", "-", "-",
                         f"not scored: {s.reason}", ""])
            continue
        rows.append([
            str(s.index), _number(s.score), _number(s.seal), _number(s.wrench),
            _number(s.quality), "yes" if s.collision else "no",
            "-" if s.instance is None else str(s.instance),
            _vector(s.position or (), POSITION_DECIMALS),
            " ".join(f"{p:.{PIXEL_DECIMALS}f}" for p in (s.pixel or ())),
        ])
    lines = [format_columns(headers, rows, [True] * 7 + [False, False])]
    scorer = f"scorer {result.scorer.name} {result.scorer.version}" if result.scorer \
        else "no learned scorer loaded"
    total_ms = result.timings_ms.get("total")
    lines.append(f"{len(result.scores)} points in the {result.frame} frame; {scorer}"
                 + (f"; {total_ms:.1f} ms" if total_ms is not None else "")
                 + f"; request {result.request_id}")
    lines.extend(f"warning: {w}" for w in result.warnings)
    return "\n".join(lines)


def format_models_table(models: ModelsResponse) -> str:
    """The loaded models as an aligned table, default marked with ``*``."""
    headers = ["", "name", "version", "policy", "points", "sha256"]
    rows = [
        [
            "*" if m.default else "",
            m.name,
            m.version,
            m.policy,
            "" if m.num_points is None else str(m.num_points),
            m.sha256[:12],
        ]
        for m in models.models
    ]
    table = format_columns(headers, rows, [False, False, False, False, True, False])
    return f"{table}\ndefault policy: {models.default_policy}"
