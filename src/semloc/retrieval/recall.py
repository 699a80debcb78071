"""Retrieval recall@k: a query succeeds at k if one of its k best-ranked references is near it."""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Iterable, Sequence
from pathlib import Path

from semloc.geometry import Pose, pose_error
from semloc.io.pairs import read_pairs


def ranked_references(pairs: Path | str | Iterable[tuple[str, str]]) -> dict[str, list[str]]:
    """{query: references in file order (= rank order)} from a pairs file or list of pairs."""
    items = read_pairs(pairs) if isinstance(pairs, (str, Path)) else list(pairs)
    ranked: dict[str, list[str]] = OrderedDict()
    for q, r in items:
        ranked.setdefault(q, []).append(r)
    return ranked


def retrieval_recall(
    pairs: Path | str | Iterable[tuple[str, str]],
    query_poses: dict[str, Pose | None],
    ref_poses: dict[str, Pose | None],
    d_m: float,
    theta_deg: float,
    ks: Sequence[int] = (1, 5, 10),
) -> dict:
    """Share of queries with a reference within ``d_m`` metres (camera centres) and ``theta_deg`` degrees
    (relative rotation angle) among their top-k retrieved images, for each k in ``ks``.

    Queries without a ground-truth pose (None) are left out; queries with a pose but no retrieved
    image count as failures. Returns ``{"recall@k": float, ..., "num_queries": n, "d_m", "theta_deg"}``.
    """
    ranked = ranked_references(pairs)
    first_hit: list[float] = []  # rank (1-based) of the first good reference, inf if none
    for q, q_pose in query_poses.items():
        if q_pose is None:
            continue
        hit = float("inf")
        for rank, r in enumerate(ranked.get(q, []), 1):
            r_pose = ref_poses.get(r)
            if r_pose is None:
                continue
            dt, dr = pose_error(r_pose, q_pose)
            if dt <= d_m and dr <= theta_deg:
                hit = rank
                break
        first_hit.append(hit)
    n = len(first_hit)
    out: dict = {f"recall@{k}": (sum(h <= k for h in first_hit) / n if n else 0.0) for k in ks}
    out.update({"num_queries": n, "d_m": float(d_m), "theta_deg": float(theta_deg)})
    return out


def recall_by_condition(
    pairs: Path | str | Iterable[tuple[str, str]],
    queries: Iterable,
    references: Iterable,
    d_m: float,
    theta_deg: float,
    ks: Sequence[int] = (1, 5, 10),
) -> dict[str, dict]:
    """:func:`retrieval_recall` per query condition and for ``"all"``, from dataset records
    (:class:`~semloc.datasets.base.ImageRecord`: ``name``, ``pose``, ``condition``)."""
    flat = _flatten(ranked_references(pairs))
    queries, ref_poses = list(queries), {r.name: r.pose for r in references}
    out = {}
    for cond in sorted({q.condition for q in queries if q.condition}) + ["all"]:
        sub = {q.name: q.pose for q in queries if cond == "all" or q.condition == cond}
        out[cond] = retrieval_recall(flat, sub, ref_poses, d_m, theta_deg, ks)
    return out


def _flatten(ranked: dict[str, list[str]]) -> list[tuple[str, str]]:
    return [(q, r) for q, refs in ranked.items() for r in refs]
