"""One typestore for reading and writing: the standard ROS types plus audio_common.

audio_common's messages are in no standard typestore; ROS 2 sqlite3 bags without
embedded definitions need them registered up front (REFERENCE.md section 4).
"""

from __future__ import annotations

from functools import lru_cache

from rosbags.typesys import Stores, get_typestore, get_types_from_msg

AUDIO_DATA = "audio_common_msgs/msg/AudioData"
AUDIO_INFO = "audio_common_msgs/msg/AudioInfo"
AUDIO_DATA_STAMPED = "audio_common_msgs/msg/AudioDataStamped"

_AUDIO_DEFS = {
    AUDIO_DATA: "uint8[] data\n",
    AUDIO_INFO: (
        "uint8 channels\nuint32 sample_rate\nstring sample_format\nuint32 bitrate\nstring coding_format\n"
    ),
    AUDIO_DATA_STAMPED: "std_msgs/Header header\naudio_common_msgs/AudioData audio\n",
}

#: Topic on which generated trials carry their metadata (object, pattern, condition, truth) as JSON.
TRIAL_INFO_TOPIC = "/slipviz/trial_info"
TRIAL_INFO_TYPE = "std_msgs/msg/String"


def _with_audio(store):
    types = {}
    for name, text in _AUDIO_DEFS.items():
        types.update(get_types_from_msg(text, name))
    store.register(types)
    return store


@lru_cache(maxsize=None)
def ros1_typestore():
    """ROS 1 Noetic types + audio_common (type names are ROS 2 style, as rosbags uses)."""
    return _with_audio(get_typestore(Stores.ROS1_NOETIC))


@lru_cache(maxsize=None)
def ros2_typestore():
    """ROS 2 Humble types + audio_common."""
    return _with_audio(get_typestore(Stores.ROS2_HUMBLE))
