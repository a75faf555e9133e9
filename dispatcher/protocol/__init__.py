"""The dispatcher's wire protocol: messages, key expressions, error codes.

Importable without Zenoh or the service: fleet_sim and clients use only this.
"""

from dispatcher.protocol.errors import Error, ErrorCode
from dispatcher.protocol.keys import ID_PATTERN, Keys, check_id
from dispatcher.protocol.messages import (
    ALGORITHMS,
    HaulTask,
    Header,
    Message,
    Metrics,
    Percentiles,
    Point,
    Region,
    Route,
    RouteRequest,
    TaskState,
    TaskStatus,
    TerrainOp,
    TerrainUpdate,
    TightTurn,
    TripReport,
    TruckState,
    TruckStatus,
    decode,
    encode,
)
from dispatcher.protocol.operator import (
    TaskCancel,
    TaskList,
    TaskQuery,
    TerrainApplied,
    TerrainHistory,
    TerrainHistoryEntry,
    TruckInfo,
    TruckList,
)
from dispatcher.protocol.traffic import Clearance, RouteSpan

__all__ = [
    "ALGORITHMS",
    "ID_PATTERN",
    "Clearance",
    "Error",
    "ErrorCode",
    "HaulTask",
    "Header",
    "Keys",
    "Message",
    "Metrics",
    "Percentiles",
    "Point",
    "Region",
    "Route",
    "RouteRequest",
    "RouteSpan",
    "TaskCancel",
    "TaskList",
    "TaskQuery",
    "TaskState",
    "TaskStatus",
    "TerrainApplied",
    "TerrainHistory",
    "TerrainHistoryEntry",
    "TerrainOp",
    "TerrainUpdate",
    "TightTurn",
    "TripReport",
    "TruckInfo",
    "TruckList",
    "TruckState",
    "TruckStatus",
    "check_id",
    "decode",
    "encode",
]
