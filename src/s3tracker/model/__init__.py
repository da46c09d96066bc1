"""The S3-Tracker network: CNN encoder, sine positions, pair transformer, random-walk matching."""

from s3tracker.model.config import CONFIGS, ModelConfig, get_config
from s3tracker.model.network import S3Net

__all__ = ["CONFIGS", "ModelConfig", "S3Net", "get_config"]
