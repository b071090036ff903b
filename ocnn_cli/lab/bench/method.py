"""What every method on the bench is: ``localize`` a scene's queries, and what else it can do.

A method gets an evaluation scene's mapping folder and localization folder (world format:
images + poses.csv) and predicts, for each query, the mapping exemplar it believes closest.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ocnn_cli.lab.navigation.policy import DistanceField


@dataclass
class Predictions:
    """Per query (in the order of the localization poses.csv): the predicted exemplar name,
    and where the method has them, rotation, feature distance and metres estimate."""

    exemplar: list[str]
    rotation_deg: np.ndarray | None
    feature_distance: np.ndarray | None
    metres: np.ndarray | None
    seconds_per_query: list[float]


class Method:
    """Base: ``localize(mapping_dir, queries_dir) -> Predictions``; ``navigator()`` says
    whether the method can drive the navigation policy."""

    name: str = ""
    has_rotation: bool = False
    has_distance: bool = False

    def localize(self, mapping_dir: Path, queries_dir: Path) -> Predictions:
        raise NotImplementedError

    def localize_each(self, mapping_dir: Path, queries_dirs: list[Path]) -> list[Predictions]:
        """``localize`` for several query folders of one map (the bench's conditions); a
        method whose map side is costly builds it once here."""
        return [self.localize(mapping_dir, q) for q in queries_dirs]

    def navigator(self) -> DistanceField | None:
        """The feature-distance field the navigation policy follows; None: cannot navigate."""
        return None


def reference_method(names: list[str]) -> str:
    """The method the others are compared with: the first O-CNN in the list, else the first."""
    return next((n for n in names if n.startswith("ocnn-")), names[0])
