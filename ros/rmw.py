"""rmw_zenoh's wire conventions, as pure functions: key expressions, liveliness tokens, QoS, attachments.

From ros2/rmw_zenoh (docs/design.md; rmw_zenoh_cpp/src/detail/liveliness_utils.cpp, attachment_helpers.cpp,
qos.cpp, rmw_service_data.cpp), the same in Jazzy, Kilted and Rolling except the attachment:

- data key: ``<domain>/<fully qualified name without outer slashes>/<DDS type>/<RIHS01 hash>``, where a
  service's type and hash are the service's own (not its Request's);
- liveliness: ``@ros2_lv/<domain>/<zid>/<node id>/<entity id>/<NN|MP|MS|SS|SC>/<enclave>/<namespace>/<node>``
  and, for endpoints, ``/<name>/<DDS type>/<hash>/<qos>``, every name with ``/`` written ``%``;
- QoS: ``<rel>:<dur>:<hist>,<depth>:<deadline s>,<ns>:<lifespan s>,<ns>:<liveliness>,<lease s>,<ns>``, each
  component empty when it equals rmw_zenoh's default (reliable, volatile, keep last 42, infinite times);
- attachment of a request, a reply and a publication: int64 LE sequence number, int64 LE source timestamp
  (ns since the epoch), then the 16-byte GID with its length byte (33 bytes). Jazzy's rmw_zenoh 0.2.0 to
  0.2.3 wrote a labelled form instead: each field preceded by its name as a length-prefixed string
  (``sequence_number``, ``source_timestamp``, ``source_gid``), 77 bytes. Both are read; a reply is written in
  the form its request came in.
"""

from __future__ import annotations

import hashlib
import struct
from dataclasses import dataclass

ADMIN_SPACE = "@ros2_lv"
NODE, PUBLISHER, SUBSCRIPTION, SERVICE, CLIENT = "NN", "MP", "MS", "SS", "SC"
GID_SIZE = 16

COMPACT = "compact"
LABELLED = "labelled"
_LABELS = (b"sequence_number", b"source_timestamp", b"source_gid")

# rmw enums (rmw/types.h)
RELIABLE, BEST_EFFORT = 1, 2
TRANSIENT_LOCAL, VOLATILE = 1, 2
KEEP_LAST, KEEP_ALL = 1, 2


def mangle(name: str) -> str:
    return name.replace("/", "%")


def demangle(name: str) -> str:
    return name.replace("%", "/")


def dds_type_name(ros_type: str) -> str:
    """``geometry_msgs/msg/Pose`` -> ``geometry_msgs::msg::dds_::Pose_`` (services and actions alike)."""
    package, kind, name = ros_type.split("/")
    return f"{package}::{kind}::dds_::{name}_"


def ros_type_name(dds_type: str) -> str | None:
    """The inverse of :func:`dds_type_name`; None for a name not of that form."""
    parts = dds_type.split("::")
    if len(parts) != 4 or parts[2] != "dds_" or not parts[3].endswith("_"):
        return None
    return f"{parts[0]}/{parts[1]}/{parts[3][:-1]}"


def fully_qualified(namespace: str, name: str) -> str:
    """``/ns`` + ``stability`` -> ``/ns/stability``; an absolute name is kept."""
    if name.startswith("/"):
        return name
    namespace = "/" + namespace.strip("/") if namespace.strip("/") else ""
    return f"{namespace}/{name}"


def data_key(domain_id: int, fq_name: str, ros_type: str, type_hash: str) -> str:
    return f"{domain_id}/{fq_name.strip('/')}/{dds_type_name(ros_type)}/{type_hash}"


def qos_string(*, reliability: int = RELIABLE, durability: int = VOLATILE, history: int = KEEP_LAST,
               depth: int = 42) -> str:
    """The QoS component of a liveliness token (deadline, lifespan and liveliness at rmw_zenoh's defaults)."""
    rel = "" if reliability == RELIABLE else str(reliability)
    dur = "" if durability == VOLATILE else str(durability)
    hist = "" if history == KEEP_LAST else str(history)
    dep = "" if depth == 42 else str(depth)
    return f"{rel}:{dur}:{hist},{dep}:,:,:,,"


# rcl's profiles, after rmw_zenoh's best_available_qos (SYSTEM_DEFAULT and zero times -> its defaults)
SERVICE_QOS = qos_string(depth=10)  # rmw_qos_profile_services_default
TOPIC_QOS = qos_string(depth=10)  # rmw_qos_profile_default (action feedback)
ACTION_STATUS_QOS = qos_string(durability=TRANSIENT_LOCAL, depth=1)  # rcl_action_qos_profile_status_default


@dataclass(frozen=True)
class Node:
    """A ROS node as rmw_zenoh announces it."""

    domain_id: int
    zid: str
    node_id: int
    name: str
    namespace: str = "/"
    enclave: str = "/"

    def token(self) -> str:
        return (f"{ADMIN_SPACE}/{self.domain_id}/{self.zid}/{self.node_id}/{self.node_id}/{NODE}/"
                f"{mangle(self.enclave)}/{mangle(self.namespace)}/{self.name}")

    def entity_token(self, entity_id: int, kind: str, fq_name: str, ros_type: str, type_hash: str,
                     qos: str) -> str:
        return (f"{ADMIN_SPACE}/{self.domain_id}/{self.zid}/{self.node_id}/{entity_id}/{kind}/"
                f"{mangle(self.enclave)}/{mangle(self.namespace)}/{self.name}/{mangle(fq_name)}/"
                f"{dds_type_name(ros_type)}/{type_hash}/{qos}")


@dataclass(frozen=True)
class Token:
    """A parsed endpoint liveliness token (node tokens have no name, type, hash or qos)."""

    domain_id: int
    zid: str
    node_id: str
    entity_id: str
    kind: str
    namespace: str
    node: str
    name: str | None = None
    dds_type: str | None = None
    type_hash: str | None = None
    qos: str | None = None


def parse_token(key: str) -> Token | None:
    parts = key.split("/")
    if len(parts) < 9 or parts[0] != ADMIN_SPACE or not parts[1].isdigit():
        return None
    token = Token(int(parts[1]), parts[2], parts[3], parts[4], parts[5], demangle(parts[7]), demangle(parts[8]))
    if len(parts) >= 13:
        return Token(token.domain_id, token.zid, token.node_id, token.entity_id, token.kind, token.namespace,
                     token.node, demangle(parts[9]), parts[10], parts[11], parts[12])
    return token


def gid_of(token: str) -> bytes:
    """A 16-byte GID for an entity, derived from its liveliness token.

    rmw_zenoh takes XXH3-128 of the token; peers only compare GIDs for identity, so a stable hash of the same
    string serves (BLAKE2b, in the standard library)."""
    return hashlib.blake2b(token.encode(), digest_size=GID_SIZE).digest()


@dataclass(frozen=True)
class Attachment:
    sequence_number: int
    source_timestamp_ns: int
    gid: bytes
    form: str = COMPACT

    def to_bytes(self) -> bytes:
        if len(self.gid) != GID_SIZE:
            raise ValueError(f"a GID has {GID_SIZE} bytes, got {len(self.gid)}")
        seq = struct.pack("<q", self.sequence_number)
        ts = struct.pack("<q", self.source_timestamp_ns)
        gid = bytes([GID_SIZE]) + self.gid
        if self.form == COMPACT:
            return seq + ts + gid
        label = [bytes([len(x)]) + x for x in _LABELS]
        return label[0] + seq + label[1] + ts + label[2] + gid

    def reply(self, timestamp_ns: int) -> "Attachment":
        """The attachment of the reply: same sequence number and GID, a new timestamp, the same form."""
        return Attachment(self.sequence_number, timestamp_ns, self.gid, self.form)


class AttachmentError(ValueError):
    pass


def parse_attachment(data: bytes | None) -> Attachment:
    """Read either form; :class:`AttachmentError` says what is wrong."""
    if not data:
        raise AttachmentError("the request carries no attachment (rmw_zenoh sends sequence number, timestamp, GID)")
    if data[:1] == bytes([len(_LABELS[0])]) and data[1:1 + len(_LABELS[0])] == _LABELS[0]:
        pos, values = 0, []
        for label, width in zip(_LABELS, (8, 8, None)):
            if data[pos:pos + 1 + len(label)] != bytes([len(label)]) + label:
                raise AttachmentError(f"labelled attachment: expected {label.decode()!r} at byte {pos}")
            pos += 1 + len(label)
            if width is None:
                n = data[pos] if pos < len(data) else -1
                if n != GID_SIZE or len(data) != pos + 1 + n:
                    raise AttachmentError(f"labelled attachment: source_gid must be {GID_SIZE} bytes and last")
                values.append(bytes(data[pos + 1:]))
            else:
                if len(data) < pos + width:
                    raise AttachmentError("labelled attachment: truncated")
                values.append(struct.unpack_from("<q", data, pos)[0])
                pos += width
        return Attachment(values[0], values[1], values[2], LABELLED)
    if len(data) != 17 + GID_SIZE or data[16] != GID_SIZE:
        raise AttachmentError(f"attachment of {len(data)} bytes: expected {17 + GID_SIZE} (int64 sequence number, "
                              f"int64 timestamp, GID length {GID_SIZE}, GID) or the labelled form")
    seq, ts = struct.unpack_from("<qq", data, 0)
    return Attachment(seq, ts, bytes(data[17:]), COMPACT)
