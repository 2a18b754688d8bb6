"""Episode bags: rosbag2 MCAP folders (``metadata.yaml`` + one ``.mcap``) written and read with rosbags.

Layout of an episode bag (the topics of ``hapfi_ros.topics``), all ``std_msgs/msg/String`` JSON but the image:
``alfred/episode`` and ``instruction`` (transient local) just before the first frame,
``camera/image_raw`` (``sensor_msgs/msg/Image`` rgb8) and ``detections`` at each step's stamp,
``alfred/expert_subgoal`` at the same stamp, ``hapfi/executed`` (the robot's report of step n-1)
just before frame n. Compression is zstd per chunk (``CompressionMode.STORAGE``), which
``mcap_ros2`` readers understand.

The ``alfred/episode`` metadata carries the ALFRED episode itself (``Episode.metadata``: task type,
``pddl_params``, the plan) and, for rendered bags, the floor plan's ``scene_objects``, so that
``alfred_sim`` runs a bag's episode closed loop without the ALFRED data (``executable_episodes``).
Where the episode has step-by-step instructions (``step_instructions`` in the metadata), the ``instruction``
message is its JSON form ``{"goal", "steps"}`` (``ros_io.instruction_message``), as a robot would send them.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from contextlib import closing
from pathlib import Path

import numpy as np
from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime
from rosbags.rosbag2 import CompressionFormat, CompressionMode, Reader, ReaderError, StoragePlugin, Writer
from rosbags.rosbag2.errors import WriterError
from rosbags.typesys import Stores, get_typestore

from hapfi_ros.alfred.synth import T0_NS, EpisodeStep, SyntheticEpisode, executed_reports, expert_message
from hapfi_ros.alfred.trajectories import Episode
from hapfi_ros.errors import InvalidInput
from hapfi_ros.jsonio import read_json_object
from hapfi_ros.ros_io import instruction_message, parse_instruction, rgb_from_image_msg, stamp_to_ns
from hapfi_ros.subgoal import SubGoal

STRING = "std_msgs/msg/String"
IMAGE = "sensor_msgs/msg/Image"
EPISODE_TOPICS = {"alfred/episode", "instruction", "camera/image_raw", "detections",
                  "alfred/expert_subgoal", "hapfi/executed"}
LATCHED_TOPICS = {"alfred/episode", "instruction"}
TYPESTORE = get_typestore(Stores.ROS2_JAZZY)


class BagError(InvalidInput):
    """A bag that is missing, unreadable, truncated or lacks what an episode bag must hold."""


def _qos(latched: bool) -> Qos:
    forever = QosTime(sec=0, nsec=0)
    return Qos(history=QosHistory.KEEP_LAST, depth=1 if latched else 10, reliability=QosReliability.RELIABLE,
               durability=QosDurability.TRANSIENT_LOCAL if latched else QosDurability.VOLATILE,
               deadline=forever, lifespan=forever, liveliness=QosLiveliness.AUTOMATIC,
               liveliness_lease_duration=forever, avoid_ros_namespace_conventions=False)


class BagWriter:
    """Writes String and Image messages into a new rosbag2 MCAP folder (zstd chunks)."""

    def __init__(self, folder: str | Path) -> None:
        self.folder = Path(folder)
        if self.folder.exists():
            raise BagError(f"{self.folder} already exists; remove it or choose another output folder")
        self.folder.parent.mkdir(parents=True, exist_ok=True)
        self._writer = Writer(self.folder, version=9, storage_plugin=StoragePlugin.MCAP)
        self._writer.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
        self._writer.open()
        self._connections: dict[str, object] = {}
        self._closed = False

    def _connection(self, topic: str, msgtype: str) -> object:
        connection = self._connections.get(topic)
        if connection is None:
            connection = self._writer.add_connection(topic, msgtype, typestore=TYPESTORE,
                                                     offered_qos_profiles=[_qos(topic in LATCHED_TOPICS)])
            self._connections[topic] = connection
        return connection

    def _write(self, topic: str, msgtype: str, message: object, stamp_ns: int) -> None:
        if self._closed:
            raise BagError(f"bag {self.folder} is closed")
        self._writer.write(self._connection(topic, msgtype), int(stamp_ns),
                           TYPESTORE.serialize_cdr(message, msgtype))

    def write_string(self, topic: str, text: str, stamp_ns: int) -> None:
        self._write(topic, STRING, TYPESTORE.types[STRING](data=text), stamp_ns)

    def write_image(self, topic: str, rgb: np.ndarray, stamp_ns: int, frame_id: str = "camera") -> None:
        if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
            raise InvalidInput(f"an rgb8 image must be (H, W, 3) uint8, got {rgb.shape} {rgb.dtype}")
        types = TYPESTORE.types
        header = types["std_msgs/msg/Header"](
            stamp=types["builtin_interfaces/msg/Time"](sec=stamp_ns // 10**9, nanosec=stamp_ns % 10**9),
            frame_id=frame_id)
        height, width = rgb.shape[:2]
        message = types[IMAGE](header=header, height=height, width=width, encoding="rgb8", is_bigendian=0,
                               step=width * 3, data=np.ascontiguousarray(rgb).reshape(-1))
        self._write(topic, IMAGE, message, stamp_ns)

    def close(self) -> None:
        """Finish the bag (metadata.yaml and the MCAP summary); safe to call more than once."""
        if self._closed:
            return
        self._closed = True
        try:
            self._writer.close()
        except WriterError as error:
            raise BagError(f"could not finish bag {self.folder}: {error}") from None

    def __enter__(self) -> BagWriter:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()


def write_episode_bag(folder: str | Path, episode: SyntheticEpisode) -> Path:
    """Write one episode as a bag folder (the topics of ``hapfi_ros.topics``) and return the folder."""
    folder = Path(folder)
    first = episode.steps[0].stamp_ns if episode.steps else T0_NS
    reports = executed_reports(episode)
    with BagWriter(folder) as bag:
        bag.write_string("alfred/episode", json.dumps(episode.metadata, sort_keys=True), first - 200_000_000)
        bag.write_string("instruction", instruction_message(episode.instruction,
                                                           episode.metadata.get("step_instructions", ())),
                         first - 100_000_000)
        report_at = {report["step"] + 1: (stamp, report) for stamp, report in reports}
        for step in episode.steps:
            if step.step in report_at:
                stamp, report = report_at[step.step]
                bag.write_string("hapfi/executed", json.dumps(report), stamp)
            bag.write_image("camera/image_raw", step.image, step.stamp_ns)
            bag.write_string("detections", json.dumps(step.detections), step.stamp_ns)
            bag.write_string("alfred/expert_subgoal", json.dumps(expert_message(episode, step)), step.stamp_ns)
    return folder


def _open_reader(folder: Path) -> Reader:
    if not folder.exists():
        raise BagError(f"no bag at {folder}")
    if not (folder / "metadata.yaml").is_file():
        raise BagError(f"{folder} is not a rosbag2 folder (no metadata.yaml); was the recording finished?")
    try:
        reader = Reader(folder)
        reader.open()
    except (ReaderError, OSError, ValueError, KeyError) as error:
        raise BagError(f"cannot open bag {folder}: {error}") from None
    return reader


def iter_bag_messages(folder: str | Path) -> Iterator[tuple[str, int, object]]:
    """``(topic, stamp_ns, message)`` for every message of a bag, in time order."""
    folder = Path(folder)
    reader = _open_reader(folder)
    try:
        for connection, stamp, raw in reader.messages():
            yield connection.topic, stamp, TYPESTORE.deserialize_cdr(raw, connection.msgtype)
    except Exception as error:  # damaged chunks raise reader, zstd and cdr errors alike
        raise BagError(f"bag {folder} is corrupt or truncated: {type(error).__name__}: {error}") from None
    finally:
        reader.close()


def image_array(message: object) -> np.ndarray:
    """A sensor_msgs/Image as an (H, W, 3) RGB uint8 array (rgb8, bgr8 or mono8) of its own."""
    try:
        return np.ascontiguousarray(rgb_from_image_msg(message))
    except InvalidInput as error:
        raise BagError(f"bad image in the bag: {error}") from None


def _json(folder: Path, topic: str, text: str) -> dict:
    return read_json_object(text, f"bag {folder}: {topic} message", BagError)


def read_episode_bag(folder: str | Path) -> SyntheticEpisode:
    """Read an episode bag back into the episode that was written."""
    folder = Path(folder)
    metadata: dict | None = None
    instruction: str | None = None
    images: list[tuple[int, np.ndarray]] = []
    detections: dict[int, dict] = {}
    experts: list[dict] = []
    topics_seen: set[str] = set()
    for topic, _, message in iter_bag_messages(folder):
        topics_seen.add(topic)
        if topic == "alfred/episode":
            metadata = _json(folder, topic, message.data)
        elif topic == "instruction":
            instruction = message.data
        elif topic == "camera/image_raw":
            stamp_ns = stamp_to_ns(message.header.stamp.sec, message.header.stamp.nanosec)
            images.append((stamp_ns, image_array(message)))
        elif topic == "detections":
            value = _json(folder, topic, message.data)
            stamp_value = value.get("stamp", {})
            detections[stamp_to_ns(stamp_value.get("sec", 0), stamp_value.get("nanosec", 0))] = value
        elif topic == "alfred/expert_subgoal":
            experts.append(_json(folder, topic, message.data))
    missing = sorted(EPISODE_TOPICS - topics_seen)
    if missing and not (missing == ["hapfi/executed"] and len(experts) == 1):
        raise BagError(f"bag {folder} is not an episode bag: missing topic(s) {', '.join(missing)}")
    if len(images) != len(experts):
        raise BagError(f"bag {folder}: {len(images)} images but {len(experts)} expert sub-goals")
    steps = []
    for (stamp_ns, image), expert in zip(images, experts, strict=True):
        if stamp_ns not in detections:
            raise BagError(f"bag {folder}: no detections with the stamp of the image at {stamp_ns} ns")
        try:
            subgoal = SubGoal.from_dict(expert)
        except InvalidInput as error:
            raise BagError(f"bag {folder}: bad expert sub-goal ({error})") from None
        steps.append(EpisodeStep(int(expert.get("step", len(steps))), stamp_ns, image, detections[stamp_ns],
                                 subgoal, bool(expert.get("recovery", False))))
    metadata = metadata or {}
    if instruction is None:
        return SyntheticEpisode(metadata, "", steps)
    try:
        parsed = parse_instruction(instruction)
    except InvalidInput as error:
        raise BagError(f"bag {folder}: bad instruction message ({error})") from None
    if parsed.steps and "step_instructions" not in metadata:  # a recording whose metadata does not carry them
        metadata["step_instructions"] = list(parsed.steps)
    return SyntheticEpisode(metadata, parsed.goal, steps)


def read_episode_metadata(folder: str | Path) -> dict:
    """An episode bag's ``alfred/episode`` metadata (its first message), without reading the frames."""
    folder = Path(folder)
    # Closed here, not when the generator is collected: an interrupt that arrives while the reader closes must
    # stop the program, not be printed as "Exception ignored" and lost.
    with closing(iter_bag_messages(folder)) as messages:
        for topic, _, message in messages:
            if topic == "alfred/episode":
                return _json(folder, topic, message.data)
    raise BagError(f"bag {folder} has no alfred/episode message")


def executable_episodes(folders: list[Path]) -> tuple[list[Episode], dict[str, list[str]]]:
    """The ALFRED episodes of episode bags (``Episode.from_metadata``) and the object types of their floor
    plans where the bags carry them (rendered bags do; ``EpisodeRun``'s ``scene_objects``)."""
    episodes, scene_objects = [], {}
    for folder in folders:
        metadata = read_episode_metadata(folder)
        try:
            episode = Episode.from_metadata(metadata)
        except InvalidInput as error:
            raise BagError(f"bag {folder}: {error}") from None
        episodes.append(episode)
        if isinstance(metadata.get("scene_objects"), list):
            scene_objects[episode.floor_plan] = [str(name) for name in metadata["scene_objects"]]
    return episodes, scene_objects


def find_episode_bags(path: str | Path) -> list[Path]:
    """One bag folder, or the bag folders inside a folder (sorted)."""
    path = Path(path)
    if not path.exists():
        raise BagError(f"no bag or folder at {path}")
    if (path / "metadata.yaml").is_file():
        return [path]
    bags = sorted(child for child in path.iterdir() if (child / "metadata.yaml").is_file()) if path.is_dir() else []
    if not bags:
        raise BagError(f"no rosbag2 folders (with metadata.yaml) in {path}")
    return bags
