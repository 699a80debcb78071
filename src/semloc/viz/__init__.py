"""Pictures of semloc's own data: keypoints, matches, localization results and maps.

Every function takes the package's types (``Features`` or keypoint arrays, match index arrays,
``LocalizationResult`` records or results.jsonl dicts, a ``Map`` / ``ReferenceModel`` / map folder)
and returns a matplotlib ``Figure`` on an Agg canvas (no display needed; save it with
:func:`save_figure`), except :func:`map_html`, which returns (and writes) one offline HTML page::

    from semloc import viz
    fig = viz.plot_matches("a.jpg", "b.jpg", feats_a, feats_b, matches, inliers)
    viz.save_figure(fig, "matches.png")
    viz.map_html("maps/door", "door.html", query=result)

The HTML report (:mod:`semloc.report`), the web service (:mod:`semloc.service`) and ``semloc viz``
draw with these functions. docs/api.md ("Visualization") shows each one's picture.
"""

from semloc.viz.common import (
    CAMERA,
    DYNAMIC,
    INLIER,
    KEYPOINT,
    OUTLIER,
    QUERY,
    UNKNOWN,
    VizError,
    figure_png,
    figure_to_array,
    load_image,
    new_figure,
    save_figure,
)
from semloc.viz.html3d import map_html, map_view_data
from semloc.viz.images import (
    match_pairs,
    plot_keypoints,
    plot_localization,
    plot_matches,
    read_results,
    reference_image,
    result_record,
)
from semloc.viz.maps import CameraView, MapGeometry, ground_basis, map_geometry, plot_map_topdown, query_cameras

__all__ = [
    "CAMERA",
    "DYNAMIC",
    "INLIER",
    "KEYPOINT",
    "OUTLIER",
    "QUERY",
    "UNKNOWN",
    "CameraView",
    "MapGeometry",
    "VizError",
    "figure_png",
    "figure_to_array",
    "ground_basis",
    "load_image",
    "map_geometry",
    "map_html",
    "map_view_data",
    "match_pairs",
    "new_figure",
    "plot_keypoints",
    "plot_localization",
    "plot_map_topdown",
    "plot_matches",
    "query_cameras",
    "read_results",
    "reference_image",
    "result_record",
    "save_figure",
]
