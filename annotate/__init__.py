"""Labelling robot-view images with Label Studio: extract frames, push them, pull a dataset, convert, propose.

The library functions behind ``semmap annotate``; the CLI (:mod:`annotate.cli`) only parses options
and calls them. Nothing here imports ``training``: a pulled dataset is a COCO or VOC folder that
``semmap train`` reads.
"""

from annotate.client import LabelStudioClient, key_kind
from annotate.convert import ConvertResult, ConvertSpec, convert_export, convert_tasks
from annotate.errors import LabelStudioAuthError, LabelStudioError, LabelStudioUnreachableError, ProjectNotFoundError
from annotate.extract import ExtractResult, ExtractSpec, extract_frames
from annotate.lsformat import LabelConfig, parse_label_config, percent_to_xyxy, xyxy_to_percent
from annotate.manifest import FrameRecord, read_manifest
from annotate.propose import ProposeResult, ProposeSpec, propose_frames
from annotate.pull import PullSpec, pull_dataset
from annotate.push import PushResult, PushSpec, push_frames

__all__ = [
    "ConvertResult",
    "ConvertSpec",
    "ExtractResult",
    "ExtractSpec",
    "FrameRecord",
    "LabelConfig",
    "LabelStudioAuthError",
    "LabelStudioClient",
    "LabelStudioError",
    "LabelStudioUnreachableError",
    "ProjectNotFoundError",
    "ProposeResult",
    "ProposeSpec",
    "PullSpec",
    "PushResult",
    "PushSpec",
    "convert_export",
    "convert_tasks",
    "extract_frames",
    "key_kind",
    "parse_label_config",
    "percent_to_xyxy",
    "propose_frames",
    "pull_dataset",
    "push_frames",
    "read_manifest",
    "xyxy_to_percent",
]
