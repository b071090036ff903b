"""Named training recipes: the settings every shipped checkpoint was trained with, in one place.

`ocnn train --recipe NAME` trains an O-CNN recipe (its options, when given, change a setting
and make the run a custom one); `ocnn train` alone is `DEFAULT_RECIPE`. `ocnn train netvlad`
is the `netvlad` recipe, whose settings are `NetVLADTrainConfig`'s defaults. Each shipped
card names its recipe (``recipe``), and tests/test_recipes.py checks that the recipe's
settings are the ones the card records.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from ocnn_cli.models.netvlad_training import NetVLADTrainConfig

# The training sets the shipped checkpoints were trained on, and the command that renders each.
# The default and NetVLAD (retrained in issue 23, seed 0) see the 10 training scenes only, the
# validation scenes held out (`--split train`). The ablation and GoogLeNet checkpoints predate
# the hold-out: their sets hold all 12 scenes (`--split train-before-holdout`).
TRAIN_DATA = "data/train10-128x256-n0.1"
BEFORE_HOLDOUT_DATA = "data/train-128x256-n0.1"
TRAINING_SETS = {
    # near samples within 0.1 m of their place, so that the loss must separate them
    TRAIN_DATA: "ocnn world generate data/train10-128x256-n0.1 --split train --places 6 "
                "--size 128x256 --near-radius 0.1",
    # the first version's set, near samples within 0.5 m (the previous default's lever run)
    "data/train10-128x256": "ocnn world generate data/train10-128x256 --split train "
                            "--places 6 --size 128x256",
    # the same two with the validation scenes in, as the older checkpoints were trained
    BEFORE_HOLDOUT_DATA: "ocnn world generate data/train-128x256-n0.1 --split "
                         "train-before-holdout --places 6 --size 128x256 --near-radius 0.1",
    "data/train-128x256": "ocnn world generate data/train-128x256 --split train-before-holdout "
                          "--places 6 --size 128x256",
}
TRAIN_DATA_COMMAND = TRAINING_SETS[TRAIN_DATA]
DEFAULT_RECIPE = "ocnn-clcr"
# The settings of an O-CNN recipe, in the order `ocnn train` declares (and records) them.
OCNN_SETTINGS = ("variant", "backbone", "size", "w", "d", "rows", "iterations", "batch",
                 "samples_per_place", "lr", "distance_scale", "positive_radius", "seed")


@dataclass(frozen=True)
class OCNNRecipe:
    """An O-CNN training run: `ocnn train`'s settings. A batch is 4 rooms x places x
    ``samples_per_place`` (the default's 32 = 4 rooms x 2 places x 4 samples); ``size``, ``w``
    and ``d`` left None take the backbone's base configuration (`BASE_CONFIGS` in
    models/training.py)."""

    name: str
    summary: str
    variant: str
    iterations: int
    positive_radius: float
    backbone: str = "efficientnet-lite0"
    size: str | None = None  # HxW model input; None: the backbone's base (Lite0: 80x160)
    w: int | None = None  # descriptor columns; None: the backbone's base (20)
    d: int | None = None  # descriptor channels; None: the backbone's base (Lite0: 64)
    rows: int = 1  # bands of the feature map's height kept in the descriptor
    batch: int = 32
    samples_per_place: int = 2
    lr: float = 3e-4  # one-cycle peak
    distance_scale: float = 8.0
    seed: int = 0
    data: str = TRAIN_DATA

    def settings(self) -> dict:
        return {name: getattr(self, name) for name in OCNN_SETTINGS}


@dataclass(frozen=True)
class NetVLADRecipe:
    """A NetVLAD training run: `ocnn train netvlad`'s settings."""

    name: str
    summary: str
    config: NetVLADTrainConfig = field(default_factory=NetVLADTrainConfig)
    data: str = TRAIN_DATA


ABLATION = ("l", "lc", "lcr", "cl", "clc", "clr")
# The default's descriptor and batch, which the ablation shares: 5 height bands of 32 channels,
# 4 rooms x 2 places x 4 samples a batch.
_DEFAULT_SHAPE = {"d": 160, "rows": 5, "samples_per_place": 4}
_ABLATION_SET = {**_DEFAULT_SHAPE, "data": BEFORE_HOLDOUT_DATA}
_RECIPES: list[OCNNRecipe | NetVLADRecipe] = [
    OCNNRecipe("ocnn-clcr", "the default: full O-CNN, EfficientNet-Lite0, 80x160, 5 height "
               "bands, near samples within 0.1 m, radius 3 m", variant="clcr", iterations=1500,
               positive_radius=3.0, **_DEFAULT_SHAPE),
    *[OCNNRecipe(f"ocnn-{v}", f"the ablation's {v}: the default's shape, all 12 scenes, 600 steps",
                 variant=v, iterations=600, positive_radius=3.0, **_ABLATION_SET)
      for v in ABLATION],
    OCNNRecipe("ocnn-clcr-ablation", "CLCR at the ablation's budget (600 steps, 12 scenes)",
               variant="clcr", iterations=600, positive_radius=3.0, **_ABLATION_SET),
    OCNNRecipe("ocnn-clcr-googlenet", "CLCR on GoogLeNet (half width, from scratch)",
               variant="clcr", iterations=600, positive_radius=1.0, backbone="googlenet",
               data="data/train-128x256"),
    NetVLADRecipe("netvlad", "the NetVLAD baseline: Lite0 trunk, K = 64, triplet loss"),
]
RECIPES: dict[str, OCNNRecipe | NetVLADRecipe] = {r.name: r for r in _RECIPES}
OCNN_RECIPES: dict[str, OCNNRecipe] = {
    name: r for name, r in RECIPES.items() if isinstance(r, OCNNRecipe)
}
