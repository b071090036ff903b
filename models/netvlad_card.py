"""A NetVLAD checkpoint's card and architecture settings, without torch (see ocnn_card.py)."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields
from typing import TYPE_CHECKING

from ocnn_cli.models.openset import check_rule
from ocnn_cli.models.zoo import Card, register

if TYPE_CHECKING:
    from ocnn_cli.models.netvlad import NetVLADModel


@dataclass(frozen=True)
class NetVLADConfig:
    """Everything that fixes a NetVLAD model's architecture (and its checkpoint's tensors)."""

    clusters: int = 64
    input_size: tuple[int, int] = (80, 160)  # (H, W)
    backbone: str = "efficientnet-lite0"
    padding: str = "zero"
    last_stage: int = 4
    output_stride: int = 8
    frozen_stages: int = 2

    def as_dict(self) -> dict:
        return {**asdict(self), "input_size": list(self.input_size)}

    @classmethod
    def from_dict(cls, data: dict) -> NetVLADConfig:
        keys = {f.name for f in fields(cls)}
        unknown = set(data) - keys
        if unknown:
            raise ValueError(f"unknown config keys {sorted(unknown)}")
        values = dict(data)
        if "input_size" in values:
            values["input_size"] = tuple(int(v) for v in values["input_size"])
        return cls(**values)


NETVLAD_DEFAULT = NetVLADConfig()


@dataclass
class NetVLADCard(Card):
    """A NetVLAD checkpoint's card: the config flat at the top level, the training settings."""

    FORMAT = "ocnn-netvlad-card/1"
    EXPORTED = True

    config: NetVLADConfig
    iterations: int = 0
    final_loss: float | None = None
    training: dict = field(default_factory=dict)  # mining radii, margin, batch, seconds...
    openset: dict | None = None  # the "not in the map" rule (models/openset.py), if fitted

    def __post_init__(self) -> None:
        self.iterations = int(self.iterations)
        self.final_loss = None if self.final_loss is None else float(self.final_loss)
        self.openset = check_rule(self.openset)

    def build_model(self) -> NetVLADModel:
        from ocnn_cli.models.netvlad import NetVLADModel

        return NetVLADModel(self.config, pretrained=False)

    def to_json(self) -> dict:
        return {"format": self.FORMAT, "method": "netvlad", **self.config.as_dict(),
                **self.fields_json()}

    @classmethod
    def from_json(cls, data: dict) -> NetVLADCard:
        keys = {f.name for f in fields(NetVLADConfig)}
        config = NetVLADConfig.from_dict({k: data[k] for k in keys if k in data})
        return cls(config=config, **cls.fields_from_json(data))


register(NetVLADCard)
