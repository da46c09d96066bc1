"""Named model configurations."""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields

from s3tracker.errors import InputError


def checked_config(cls: type, d, integers: dict[str, tuple[int, int]],
                   integer_lists: dict[str, tuple[int, int, int]], what: str = "checkpoint config") -> dict:
    """The checks every network config read from a checkpoint goes through (so a corrupt or
    hostile file cannot ask for a network of absurd size): `d` must be a JSON object with
    only `cls`'s fields and a string `name`; each key of `integers` an integer in [lo, hi];
    each key of `integer_lists` (n, lo, hi) a list of n such integers. Returns a copy of `d`
    with the lists as tuples, ready for `cls(**d)`; `InputError` otherwise. Used by
    ModelConfig and VisibilityConfig; then `check_parameter_count` on the built config."""
    if not isinstance(d, dict):
        raise InputError(f"{what} must be a JSON object, found a JSON {type(d).__name__}")
    unknown = set(d) - {f.name for f in fields(cls)}
    if unknown or "name" not in d:
        raise InputError(f"{what} has unknown or missing keys: {sorted(unknown) or ['name']}")
    if not isinstance(d["name"], str):
        raise InputError(f"{what}: name must be a string")

    def integer(key: str, v, lo: int, hi: int) -> int:
        if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi:
            raise InputError(f"{what}: {key} must be an integer in [{lo}, {hi}], found {str(v)[:40]!r}")
        return v

    d = dict(d)
    for key, (n, lo, hi) in integer_lists.items():
        if key in d:
            v = d[key]
            if not isinstance(v, (list, tuple)) or len(v) != n:
                raise InputError(f"{what}: {key} must be a list of {n} integers, found {str(v)[:40]!r}")
            d[key] = tuple(integer(key, x, lo, hi) for x in v)
    for key, (lo, hi) in integers.items():
        if key in d:
            integer(key, d[key], lo, hi)
    return d


def check_parameter_count(count: int, what: str = "checkpoint config") -> None:
    """`InputError` when a config describes more than MAX_PARAMETERS parameters."""
    if count > MAX_PARAMETERS:
        raise InputError(f"{what} describes a network of about {count:.2g} parameters, more than this "
                         f"s3tracker builds ({MAX_PARAMETERS:.0e})")


@dataclass(frozen=True)
class ModelConfig:
    """Architecture and working resolution of one S3-Tracker model.

    channels: encoder stage widths; stride: feature stride (4 or 8); dim: feature width d;
    blocks: transformer blocks; windows: attention windows per side (1 = global attention,
    2 = 2x2 windows with a half-window shift on odd blocks); image_size: (H, W) pixels the
    network sees, in training and in tracking (frames are resized to it).
    """

    name: str
    channels: tuple[int, int, int] = (64, 96, 128)
    stride: int = 4
    dim: int = 128
    blocks: int = 6
    windows: int = 2
    ffn_expansion: int = 4
    image_size: tuple[int, int] = (320, 384)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "ModelConfig":
        """Parse a checkpoint's config, checking every field's type and range (so a corrupt or
        hostile file cannot ask for a network of absurd size); `InputError` otherwise."""
        d = checked_config(cls, d, {"dim": (1, 4096), "blocks": (1, 64), "windows": (1, 64),
                                    "ffn_expansion": (1, 16), "stride": (1, 8)},
                           {"channels": (3, 1, 4096), "image_size": (2, 16, 16384)})
        cfg = cls(**d)
        if cfg.stride not in (4, 8) or cfg.dim % 4:
            raise InputError(f"checkpoint config is not a valid model (stride must be 4 or 8, dim a "
                             f"multiple of 4): {str(d)[:200]}")
        check_parameter_count(cfg.approx_parameters())
        return cfg

    def approx_parameters(self) -> int:
        """A lower estimate of the network's parameter count (convolutions and attention)."""
        c1, c2, c3 = self.channels
        convs = 36 * 3 * c1 + 18 * (c1 * c1 + c1 * c2 + c2 * c2 + c2 * c3 + c3 * c3) + c3 * self.dim
        return convs + self.blocks * (8 + 2 * self.ffn_expansion) * self.dim ** 2


MAX_PARAMETERS = 30_000_000
"""The largest network (estimated by `ModelConfig.approx_parameters`) a checkpoint may
describe: over ten times the "base" config, and small enough to build in memory."""


CONFIGS: dict[str, ModelConfig] = {
    # Trains and tracks on 2 CPU cores: stride 8, 2x2 shifted windows over a 32x40 map.
    "small": ModelConfig("small", channels=(32, 48, 64), stride=8, dim=64, blocks=3, windows=2,
                         ffn_expansion=2, image_size=(256, 320)),
    # GMRW's size (GMFlow encoder, 6 blocks, d=128, 2x2 shifted windows), for GPUs.
    "base": ModelConfig("base", channels=(64, 96, 128), stride=4, dim=128, blocks=6, windows=2,
                        ffn_expansion=4, image_size=(320, 384)),
}


def get_config(name: str) -> ModelConfig:
    if name not in CONFIGS:
        raise InputError(f"unknown model config '{name}' (choose from: {', '.join(CONFIGS)})")
    return CONFIGS[name]
