"""The shipped results are what the code computes now: a few points of every shipped study,
recomputed, equal the committed frames bit for bit (docs/model.md, "Contacts with friction":
the default contact groups keep the rolling model). A change to the engine that moves any
shipped number, even in the last bit, fails here; rerun the study and say why."""

from __future__ import annotations

import numpy as np
import pytest

from ndsweep.study.io import load
from ndsweep.study.spec import load_study
from ndsweep.study.sweep import compute_chunk

from .helpers import ROOT

SHIPPED = (
    "table2",
    "fig7",
    "design_map",
    "climb_map",
    "fig2",
    "friction_map",
    "fig7_friction",
    "approach",
)


@pytest.mark.parametrize("name", SHIPPED)
def test_shipped_study_points_are_reproduced_exactly(name):
    df = load(ROOT / "results" / f"{name}.parquet")
    study = load_study(ROOT / "studies" / f"{name}.toml")
    assert study.digest == df.attrs["ndsweep"]["study_digest"]  # the shipped study file
    n = study.n_points
    index = np.unique(np.array([0, n // 3, n - 1]))
    for k, kind in enumerate(study.inputs):
        rows = compute_chunk(study, kind, index)  # the study's own chunk size
        stored = df.iloc[k * n + index].reset_index(drop=True)
        for col in rows.columns:
            a, b = rows[col].to_numpy(), stored[col].to_numpy()
            same = (a == b) | (np.isnan(a) & np.isnan(b)) if a.dtype.kind == "f" else a == b
            assert np.all(same), (name, kind, col, a, b)
