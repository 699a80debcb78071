"""The thesis's claims that semloc's studies test, with the thesis's own numbers.

Each :class:`Claim` names the study whose runs test it and its rows: a condition of that study
compared with a baseline of the same study, per query, across every city
(:mod:`semloc.experiments.pooled`). A row's ``direction`` is what the thesis asserts:

* ``+`` — the condition localizes more queries than the baseline (superiority);
* ``-`` — it localizes fewer;
* ``>=`` — at least as many (non-inferiority, the thesis's §8.1 hypothesis for masking).

``thesis_effect`` is the thesis's own difference in recall (percentage points) at semloc's default
thresholds (0.25 m, 2° / 0.5 m, 5° / 5 m, 10°: the Aachen thresholds of Tables 8.1 and 10.7), or
None where the thesis reports no comparable figure.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from semloc.experiments.cities_config import CitiesConfig
from semloc.experiments.filtering_sweep import point_label

#: Aachen v1.1 day, Table 10.7: Original HLoc 86.8 / 94.3 / 98.3, filtered 87.0 / 94.5 / 98.3
AACHEN_FILTERING = [0.2, 0.2, 0.0]


@dataclass
class ClaimRow:
    condition: str  # label of the condition in the study's records
    baseline: str  # label of the baseline
    direction: str  # "+", "-" or ">="
    thesis_effect: list[float] | None = None  # pp per threshold, condition - baseline
    thesis_text: str = ""  # the thesis's numbers for this row

    @property
    def name(self) -> str:
        return f"{self.condition} vs {self.baseline}"


@dataclass
class Claim:
    id: str
    study: str
    text: str  # the claim, in the thesis's terms
    source: str  # where the thesis makes it
    thesis_numbers: str  # the thesis's own figures, quoted
    rows: list[ClaimRow] = field(default_factory=list)


def filtering_claim(variants: list[str]) -> Claim:
    rows = []
    for v in variants:
        if v == "none":
            continue
        if v == "query-drop":
            rows.append(ClaimRow(v, "none", "+", AACHEN_FILTERING, "Aachen day: +0.2 / +0.2 / 0.0 (Table 10.7)"))
        else:
            rows.append(ClaimRow(v, "none", "+", None, "not in the thesis (its §10.3 hypothesis, semloc's variant)"))
    return Claim(
        "filtering",
        "filtering",
        "Removing the query's dynamic (human + vehicle) keypoints improves localization",
        "§10.3 hypothesis, §10.6 Tables 10.3–10.7, §10.7",
        "4Seasons (0.1 / 0.2 / 0.5 m): training 88.3 / 97.7 / 98.9 → 92.4 / 99.6 / 100.0, validation "
        "81.8 / 96.2 / 99.7 → 89.4 / 98.3 / 100.0, test0 92.5 / 97.8 / 99.2 → 93.8 / 98.7 / 99.8, test1 "
        "67.9 / 94.0 / 98.9 → 69.8 / 94.6 / 98.8 (one-sided Wilcoxon over the table percentages, p = 0.016); "
        "Aachen day (0.25 m, 2° / 0.5 m, 5° / 5 m, 10°) 86.8 / 94.3 / 98.3 → 87.0 / 94.5 / 98.3 (Friedman over "
        "3 runs, p = 0.68: not significant)",
        rows,
    )


def masking_claim() -> Claim:
    return Claim(
        "masking",
        "masking",
        "Masking humans (h) or vehicles (v) out of the images localizes at least as well as no masking "
        "(h best, v second); combinations with nature (n) do worse",
        "§8.1 hypothesis, Tables 8.1 and 8.2, §8.6",
        "Aachen day, mean of 5 runs: Original HLoc 89.6 / 95.4 / 98.8, h 89.6 / 95.5 / 98.8, "
        "v 89.4 / 95.4 / 98.8, n 88.5 / 94.9 / 98.5 (no test of significance)",
        [
            ClaimRow("h", "none", ">=", [0.0, 0.1, 0.0], "h − Original: 0.0 / +0.1 / 0.0"),
            ClaimRow("v", "none", ">=", [-0.2, 0.0, 0.0], "v − Original: −0.2 / 0.0 / 0.0"),
            ClaimRow("n", "none", "-", [-1.1, -0.5, -0.3], "n − Original: −1.1 / −0.5 / −0.3"),
        ],
    )


def sweep_claim(levels: list[float]) -> Claim:
    rows = []
    for s in levels:
        cond, base = point_label(s, 0.0), point_label(s, 1.0)
        if round(100 * s) == 100:
            rows.append(ClaimRow(cond, base, "+", AACHEN_FILTERING, "100 % static = Table 10.7: +0.2 / +0.2 / 0.0"))
        else:
            rows.append(ClaimRow(cond, base, "+", None, "Figs. 10.3–10.30: the curves without dynamic KPs lie above"))
    return Claim(
        "sweep",
        "sweep",
        "With fewer static keypoints left, localization without the dynamic keypoints is better "
        "(most of all at 10–30 % of the static keypoints kept)",
        "§10.3, Figs. 10.3–10.30, §10.8",
        "figures only (no table): 'the results performed better in 10–30 % kept static keypoints'",
        rows,
    )


def noise_claim(conf: CitiesConfig) -> Claim:
    rows = []
    for level in conf.noise.levels:
        for v in conf.noise.variants:
            effect = AACHEN_FILTERING if v == "query-drop" else None
            text = "predicted masks, Aachen day: +0.2 / +0.2 / 0.0" if effect else "not in the thesis"
            rows.append(ClaimRow(f"{v}@{level.name}", "none", "+", effect, text))
    return Claim(
        "noise",
        "noise",
        "The filtering gain does not need perfect masks (the thesis filtered with HRNet-OCR predictions, "
        "not ground truth)",
        "§10.4 (masks predicted by HRNet-OCR), Table 10.7",
        "the thesis's filtering numbers above were measured with predicted masks",
        rows,
    )


def thesis_claims(conf: CitiesConfig) -> list[Claim]:
    """The claims the studies of ``conf`` test (only the studies it runs)."""
    out = []
    if "filtering" in conf.studies:
        out.append(filtering_claim(list(conf.filtering.variants)))
    if "masking" in conf.studies:
        out.append(masking_claim())
    if "sweep" in conf.studies:
        out.append(sweep_claim(list(conf.claims.sweep_levels)))
    if "noise" in conf.studies:
        out.append(noise_claim(conf))
    return [c for c in out if c.rows]
