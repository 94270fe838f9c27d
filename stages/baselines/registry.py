"""Every completion baseline by name: what `evaluate` and `bench/quality.py` list.

`BASELINES` maps a method's name to its function; all keep the contract of
`stages.baselines.surface`, `fill(texture, known, surface, **options) -> completed`. Options by
method: `fsr` takes `max_size`, `telea` `radius`, `geometry_nn` needs `rng` (a
`numpy.random.Generator`) and takes its tuning keywords and a `caster`, `surface_knn` and
`surface_kriging` need `rng` and take `k`; `nearest` and `mean_colour` take none.

The registry is its own module, not the package's `__init__`, so that importing one baseline
module (the completion imports `uv_inpaint.nearest_known`) does not make every baseline part of
that importer's code fingerprint.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from types import MappingProxyType

import numpy as np

from stages.baselines.geometry_nn import geometry_nn_fill
from stages.baselines.mean_colour import mean_colour_fill
from stages.baselines.surface_knn import surface_knn_fill
from stages.baselines.surface_kriging import surface_kriging_fill
from stages.baselines.uv_inpaint import fsr_fill, nearest_fill, telea_fill

Baseline = Callable[..., np.ndarray]
"""(texture (T, T, 3) float, known (T, T) bool, surface SurfaceData, **options) -> (T, T, 3)."""

BASELINES: Mapping[str, Baseline] = MappingProxyType(
    {
        "telea": telea_fill,
        "fsr": fsr_fill,
        "nearest": nearest_fill,
        "mean_colour": mean_colour_fill,
        "geometry_nn": geometry_nn_fill,
        "surface_knn": surface_knn_fill,
        "surface_kriging": surface_kriging_fill,
    }
)
