"""The DisLoc baseline on the bench: each image's four NFoV views, SIFT, `DislocIndex`.

Views are the world's rendered 256x256 ones where a folder has them (`ocnn_cli.lab.nfov`), else
cut from the panorama at `nfov_size` (cube side faces at yaw 0/90/180/270), so any mapping
and localization folder of panoramas works.
Per-query time counts reading the views (or cutting them), SIFT, their visual words and
retrieval; building the index over the map is not counted, as for the O-CNN map.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from ocnn_cli.lab.bench.method import Method, Predictions
from ocnn_cli.lab.disloc_vocabulary import SHIPPED as VOCABULARY
from ocnn_cli.lab.nfov import pose_views
from ocnn_cli.models.disloc import DislocIndex, DislocSettings, Vocabulary, Words, sift_descriptors
from ocnn_cli.models.poses import read_poses

NFOV_SIZE = 128  # a 90-degree view of a 256-wide panorama holds ~80 px: a little upsampled


class DislocMethod(Method):
    """DisLoc with geometric burstiness; the mode of the four views' answers."""

    name = "disloc"
    has_rotation = False
    has_distance = False

    def __init__(self, vocabulary: str | Path = VOCABULARY, nfov_size: int = NFOV_SIZE,
                 settings: DislocSettings = DislocSettings()) -> None:
        self.vocabulary = Vocabulary.load(vocabulary)
        self.nfov_size = nfov_size
        self.settings = settings

    def views(self, path: Path) -> list[Words]:
        """The four NFoV views of one panorama: RootSIFT, quantized in the vocabulary."""
        return [self.vocabulary.quantize(sift_descriptors(v))
                for v in pose_views(path.parent, path.name, self.nfov_size)]

    def localize(self, mapping_dir: Path, queries_dir: Path) -> Predictions:
        return self.localize_each(mapping_dir, [queries_dir])[0]

    def localize_each(self, mapping_dir: Path, queries_dirs: list[Path]) -> list[Predictions]:
        """One index over ``mapping_dir``, searched by every query folder in turn."""
        map_poses = read_poses(Path(mapping_dir) / "poses.csv")
        names = list(map_poses)
        exemplars = [Words.join(self.views(Path(mapping_dir) / n)) for n in names]
        positions = np.array([(map_poses[n].x, map_poses[n].y) for n in names])
        index = DislocIndex(self.vocabulary, exemplars, positions, self.settings)
        return [self._search(index, names, Path(q)) for q in queries_dirs]

    def _search(self, index: DislocIndex, names: list[str], queries_dir: Path) -> Predictions:
        predicted, seconds = [], []
        for name in read_poses(queries_dir / "poses.csv"):
            start = time.perf_counter()
            predicted.append(names[index.locate(self.views(queries_dir / name))])
            seconds.append(time.perf_counter() - start)
        return Predictions(exemplar=predicted, rotation_deg=None, feature_distance=None,
                           metres=None, seconds_per_query=seconds)
