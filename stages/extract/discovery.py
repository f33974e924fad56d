"""Which topic plays which role, decided by message type first and topic name second.

Real bags name topics freely (``/camera/color/image_raw``, ``/rgb/image``, ``/d435/depth/...``) but the
message types are fixed, so types narrow the candidates and names only break ties. Every choice can
be overridden in params (``extract.topics``).
"""

from __future__ import annotations

import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

IMAGE_TYPES = ("sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage")
ODOM_TYPE = "nav_msgs/msg/Odometry"
TF_TYPE = "tf2_msgs/msg/TFMessage"

_TRUTH = re.compile(r"ground_?truth|/gt\b|_gt\b|truth|mocap|vicon", re.I)
_DEPTH = re.compile(r"depth", re.I)
_LABEL = re.compile(r"label|mask|segment|annotation", re.I)
_AFFECTED = re.compile(r"affected", re.I)
_ROBOT_MASK = re.compile(r"robot_?mask", re.I)


@dataclass(frozen=True)
class TopicInfo:
    topic: str
    msgtype: str
    count: int
    rate_hz: float
    role: str | None = None


#: What extract needs of a bag, by role (the key of extract.topics that names its topic), and what it can use.
NEEDED_ROLES = {"color": "color image", "depth": "depth (aligned to color)", "odom": "wheel odometry"}
OPTIONAL_ROLES = {
    "labels": "labels (to train and evaluate)",
    "camera_info": "CameraInfo",
    "imu": "IMU",
    "affected": "per-pixel nuisance flags (ground truth)",
    "robot_mask": "robot mask",
}


def missing_roles(roles: Mapping[str, str]) -> list[str]:
    """The needed roles no topic plays (odometry may come from /tf as well)."""
    return [role for role in NEEDED_ROLES if role not in roles and not (role == "odom" and "tf" in roles)]


def how_to_name_topics(missing: Sequence[str]) -> str:
    """The one way to tell extract which topic plays a role, shown with the roles that are missing."""
    keys = ", ".join(f"extract.topics.{role}" for role in missing)
    example = ", ".join(f"{role}: /your/{role}/topic" for role in missing)
    return (
        f"If the bag has it under another name or type, name the topic as {keys} in a params file "
        f"(extract: {{topics: {{{example}}}}}) and pass --params FILE; `croptrail extract --list-topics BAG` lists "
        "the bag's topics."
    )


def _score(topic: str, preferred: Sequence[str]) -> tuple[int, int, str]:
    """Lower is better: the first preferred word found, then shorter names, then alphabetical."""
    rank = next((k for k, word in enumerate(preferred) if word in topic.lower()), len(preferred))
    return (rank, len(topic), topic)


def assign_roles(topics: Mapping[str, str], overrides: Mapping[str, str | None] | None = None) -> dict[str, str]:
    """Role -> topic for the topics of one bag (``topics`` maps topic -> message type)."""
    chosen: dict[str, str] = {k: v for k, v in (overrides or {}).items() if v}
    images = [t for t, m in topics.items() if m in IMAGE_TYPES]
    depth = [t for t in images if _DEPTH.search(t)]
    affected = [t for t in images if _AFFECTED.search(t) and t not in depth]
    robot = [t for t in images if _ROBOT_MASK.search(t) and t not in depth and t not in affected]
    masks = {*affected, *robot}
    labels = [t for t in images if _LABEL.search(t) and t not in depth and t not in masks]
    colour = [t for t in images if t not in depth and t not in labels and t not in masks]
    odometry = [t for t, m in topics.items() if m == ODOM_TYPE]
    roles: dict[str, str] = {}

    def pick(role: str, candidates: Sequence[str], preferred: Sequence[str]) -> None:
        if candidates:
            roles[role] = min(candidates, key=lambda t: _score(t, preferred))

    # Raw images before compressed ones: both are often recorded, the raw one is lossless.
    pick("color", colour, ("color/image_raw", "color", "rgb", "image_raw", "image"))
    if "color" in roles and topics[roles["color"]] == "sensor_msgs/msg/CompressedImage":
        raw = [t for t in colour if topics[t] == "sensor_msgs/msg/Image"]
        if raw:
            pick("color", raw, ("color", "rgb", "image_raw"))
    pick("depth", depth, ("aligned_depth_to_color", "aligned", "depth/image_raw", "depth"))
    pick("labels", labels, ("labels", "label", "mask"))
    pick("affected", affected, ("affected",))
    pick("robot_mask", robot, ("robot_mask", "robot"))
    infos = [t for t, m in topics.items() if m == "sensor_msgs/msg/CameraInfo"]
    colour_ns = roles.get("color", "").rsplit("/", 2)[0]
    pick("camera_info", [t for t in infos if t.startswith(colour_ns)] or infos, ("color", "rgb", "camera_info"))
    pick("odom", [t for t in odometry if not _TRUTH.search(t)], ("wheel", "odom"))
    pick("ground_truth", [t for t in odometry if _TRUTH.search(t)], ("ground_truth", "truth"))
    pick("imu", [t for t, m in topics.items() if m == "sensor_msgs/msg/Imu"], ("imu/data", "imu"))
    for role, name in (("tf_static", "/tf_static"), ("tf", "/tf")):
        if topics.get(name) == TF_TYPE:
            roles[role] = name
    for role, topic in chosen.items():
        roles[role] = topic
    return roles


def describe_topics(
    topics: Mapping[str, str], counts: Mapping[str, int], duration_s: float, roles: Mapping[str, str]
) -> list[TopicInfo]:
    by_topic = {t: r for r, t in roles.items()}
    return [
        TopicInfo(t, m, counts.get(t, 0), counts.get(t, 0) / duration_s if duration_s > 0 else 0.0, by_topic.get(t))
        for t, m in sorted(topics.items())
    ]
