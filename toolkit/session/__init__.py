"""Reading and writing logged robot sessions (ROS1, ROS2 sqlite3/mcap, bare MCAP)."""

from toolkit.session.inspect import InspectReport, inspect_session
from toolkit.session.reader import RawMessage, Session, TopicInfo, detect_format, open_session
from toolkit.session.roles import Roles, detect_roles
from toolkit.session.sync import FrameIterator, SyncStats
from toolkit.session.tf import TFBuffer
from toolkit.session.writer import SESSION_FORMATS, SessionWriter

__all__ = [
    "SESSION_FORMATS",
    "FrameIterator",
    "InspectReport",
    "RawMessage",
    "Roles",
    "Session",
    "SessionWriter",
    "SyncStats",
    "TFBuffer",
    "TopicInfo",
    "detect_format",
    "detect_roles",
    "inspect_session",
    "open_session",
]
