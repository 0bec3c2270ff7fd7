"""Interop with the official UniM²AE releases: the fine-tuned detector checkpoints and the pre-training export,
mapped onto this project's modules by explicit key tables (docs/interop.md)."""

from unim2ae.downstream.interop.convert import (
    DETECTOR_LAYOUT,
    PRETRAIN_FULL_LAYOUT,
    PRETRAIN_LAYOUT,
    detect_layout,
    detector_rules,
    load_official,
    official_detector_state_dict_to_ours,
    official_pretrain_export_to_ours,
    official_pretrain_to_ours,
    pretrain_export_rules,
    read_official,
)
from unim2ae.downstream.interop.rules import InteropError, InteropReport, KeyRule

__all__ = [
    "DETECTOR_LAYOUT",
    "PRETRAIN_FULL_LAYOUT",
    "PRETRAIN_LAYOUT",
    "InteropError",
    "InteropReport",
    "KeyRule",
    "detect_layout",
    "detector_rules",
    "load_official",
    "official_detector_state_dict_to_ours",
    "official_pretrain_export_to_ours",
    "official_pretrain_to_ours",
    "pretrain_export_rules",
    "read_official",
]
