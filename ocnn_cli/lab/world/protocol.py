"""The evaluation protocol: every setting that decides a test split (paper Sec. IV).

Kept free of the renderer, so that the CLI can show the defaults without importing torch.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

PANORAMA_SIZE = (128, 256)  # (H, W) of the world's panoramas: training sets, maps, queries
SPARSE_SPACING = 0.5  # metres: navigation's map, and the split of the shipped results
DENSE_SPACING = 0.1  # metres: the paper's maps, a robot recording at 5 Hz
QUERIES_PER_ROOM = 500  # the paper: 830 a room on average
NFOV_SIZE = 256  # side of the rendered NFoV views
NFOV_DIR = "nfov"  # the NFoV views' subfolder of a mapping or localization folder
NFOV_QUALITY = 85  # JPEG quality of the NFoV views (as many SIFT keypoints as 95, half the bytes)
REARRANGED = "localization-rearranged"  # the rearranged condition's query folder


@dataclass(frozen=True)
class TestSplit:
    """Every setting that decides a test split's images (so: the bench's cache key).

    queries_per_scene > 0 gives the sparse split of earlier runs: queries area-uniform over
    a scene (then queries_per_room is not used, and there is no rearranged condition).
    """

    __test__ = False  # not a pytest test class, whatever its name

    spacing: float = DENSE_SPACING
    lane_spacing: float = 4.0
    queries_per_room: int = QUERIES_PER_ROOM
    queries_per_scene: int = 0
    max_distance: float = 3.0
    seed: int = 0
    appearance_change: bool = True
    nfov_size: int = NFOV_SIZE
    rearranged: bool = False
    size: tuple[int, int] = PANORAMA_SIZE

    def __post_init__(self) -> None:
        if self.spacing <= 0 or self.lane_spacing <= 0 or self.max_distance <= 0:
            raise ValueError("spacing, lane spacing and max distance must be > 0")
        if self.queries_per_room < 0 or self.queries_per_scene < 0 or self.nfov_size < 0:
            raise ValueError("query counts and the NFoV size must be >= 0")
        if self.rearranged and self.queries_per_scene:
            raise ValueError("the rearranged condition needs queries per room, not per scene")
        if self.size[1] != 2 * self.size[0]:
            raise ValueError(f"a panorama is H x 2H, got {self.size[0]}x{self.size[1]}")

    @property
    def name(self) -> str:
        """A folder name that spells out every setting."""
        queries = (f"q{self.queries_per_scene}" if self.queries_per_scene
                   else f"r{self.queries_per_room}")
        return (f"test-{self.size[0]}x{self.size[1]}-seed{self.seed}-s{self.spacing:g}"
                f"-l{self.lane_spacing:g}-{queries}-d{self.max_distance:g}"
                f"{'' if self.appearance_change else '-canonical'}-nfov{self.nfov_size}"
                f"{'-rearranged' if self.rearranged else ''}")

    def to_dict(self) -> dict[str, object]:
        return asdict(self)


def nfov_paths(folder: Path, name: str) -> list[Path]:
    """Where the four NFoV views of image `name` in `folder` are (yaw + 0, 90, 180, 270)."""
    stem = Path(name).stem
    return [Path(folder) / NFOV_DIR / f"{stem}_v{v}.jpg" for v in range(4)]
