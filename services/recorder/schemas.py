"""JSON schemas of the recorded channels.

Raw channels carry the contract's msgpack maps verbatim (``message_encoding = "msgpack"``). MessagePack
is self-describing, so a schema is not required by MCAP; we still attach a JSON schema per message type
(``schema_encoding = "jsonschema"``) describing the map (field names, types, units) so a viewer can list
the fields before decoding, and a reader knows what each field means. The schema is generated from the
message's field declarations in the contract, never written here.

The Foxglove view channels (``foxglove.FrameTransforms``, scene, joint states) are not made here:
``services/viewer/export.py`` adds them to a finished recording with Foxglove's own JSON schemas
(vendored in ``services/viewer``).
"""

from __future__ import annotations

import json
from typing import Any

from exo_ul8.messages import SCHEMA_PREFIX, Message, json_schema


def message_json_schema(msg_type: type[Message]) -> dict[str, Any]:
    """JSON Schema (draft 2020-12) of the map of ``msg_type``, generated from its field declarations
    (:func:`exo_ul8.messages.json_schema`)."""
    return json_schema(msg_type)


def schema_name(msg_type: type[Message]) -> str:
    return f"{SCHEMA_PREFIX}{msg_type.__name__}"


def schema_bytes(msg_type: type[Message]) -> bytes:
    return json.dumps(message_json_schema(msg_type), ensure_ascii=False, separators=(",", ":")).encode()
