"""PTP (ISO 15740) on the wire: container layout, operation, response and event codes, and the
datasets (DeviceInfo, ObjectInfo) with their little-endian reader and packers."""

from __future__ import annotations

import struct
import time
from dataclasses import dataclass
from typing import Any

from rig.camera import CameraError

# container types
COMMAND, DATA, RESPONSE, EVENT = 1, 2, 3, 4
HEADER = struct.Struct("<IHHI")

# operation codes
OC_GET_DEVICE_INFO = 0x1001
OC_OPEN_SESSION = 0x1002
OC_CLOSE_SESSION = 0x1003
OC_GET_STORAGE_IDS = 0x1004
OC_GET_STORAGE_INFO = 0x1005
OC_GET_OBJECT_HANDLES = 0x1007
OC_GET_OBJECT_INFO = 0x1008
OC_GET_OBJECT = 0x1009
OC_DELETE_OBJECT = 0x100B
OC_INITIATE_CAPTURE = 0x100E
OC_GET_DEVICE_PROP_DESC = 0x1014
OC_GET_DEVICE_PROP_VALUE = 0x1015
OC_SET_DEVICE_PROP_VALUE = 0x1016
OC_NIKON_CAPTURE_SDRAM = 0x90C0
OC_NIKON_GET_EVENT = 0x90C7
OC_NIKON_DEVICE_READY = 0x90C8
OC_NIKON_START_LIVE_VIEW = 0x9201
OC_NIKON_END_LIVE_VIEW = 0x9202
OC_NIKON_GET_LIVE_VIEW_IMAGE = 0x9203
OC_CANON_SET_DEVICE_PROP_VALUE_EX = 0x9110
OC_CANON_REMOTE_RELEASE = 0x910F
OC_CANON_SET_REMOTE_MODE = 0x9114
OC_CANON_SET_EVENT_MODE = 0x9115
OC_CANON_GET_EVENT = 0x9116
OC_CANON_REMOTE_RELEASE_ON = 0x9128
OC_CANON_REMOTE_RELEASE_OFF = 0x9129
OC_CANON_GET_VIEWFINDER_DATA = 0x9153
# operations whose data phase goes from the host to the camera
DATA_OUT_OPERATIONS = {OC_SET_DEVICE_PROP_VALUE, OC_CANON_SET_DEVICE_PROP_VALUE_EX}

# response codes
RC_OK = 0x2001
RC_GENERAL_ERROR = 0x2002
RC_SESSION_NOT_OPEN = 0x2003
RC_OPERATION_NOT_SUPPORTED = 0x2005
RC_INVALID_OBJECT_HANDLE = 0x2009
RC_DEVICE_PROP_NOT_SUPPORTED = 0x200A
RC_STORE_FULL = 0x200C
RC_ACCESS_DENIED = 0x200F
RC_DEVICE_BUSY = 0x2019
RC_INVALID_DEVICE_PROP_FORMAT = 0x201B
RC_INVALID_DEVICE_PROP_VALUE = 0x201C
RC_SESSION_ALREADY_OPEN = 0x201E
RC_NIKON_NOT_LIVE_VIEW = 0xA00B
RC_CANON_NOT_READY = 0xA102
RESPONSE_NAMES = {
    RC_GENERAL_ERROR: "general error",
    RC_OPERATION_NOT_SUPPORTED: "operation not supported",
    RC_DEVICE_PROP_NOT_SUPPORTED: "property not supported",
    RC_STORE_FULL: "card full",
    RC_ACCESS_DENIED: "access denied",
    RC_DEVICE_BUSY: "device busy",
    RC_INVALID_DEVICE_PROP_FORMAT: "invalid property format",
    RC_INVALID_DEVICE_PROP_VALUE: "invalid property value",
    0x201D: "invalid parameter",
}

# device property codes
DPC_BATTERY_LEVEL = 0x5001
DPC_COMPRESSION_SETTING = 0x5004
DPC_WHITE_BALANCE = 0x5005
DPC_F_NUMBER = 0x5007
DPC_FOCUS_MODE = 0x500A
DPC_EXPOSURE_TIME = 0x500D
DPC_EXPOSURE_INDEX = 0x500F
DPC_CANON_EVF_OUTPUT_DEVICE = 0xD1B0  # 2: live view to the PC, 0: off

# data type codes of property values
DT_INT8, DT_UINT8, DT_INT16, DT_UINT16, DT_INT32, DT_UINT32 = 1, 2, 3, 4, 5, 6
DT_STRING = 0xFFFF
_DT_FORMAT = {DT_INT8: "<b", DT_UINT8: "<B", DT_INT16: "<h", DT_UINT16: "<H", DT_INT32: "<i",
              DT_UINT32: "<I"}  # fmt: skip

# event codes
EC_OBJECT_ADDED = 0x4002
EC_DEVICE_PROP_CHANGED = 0x4006
EC_CAPTURE_COMPLETE = 0x400D
EC_NIKON_OBJECT_ADDED_IN_SDRAM = 0xC101
EC_CANON_OBJECT_ADDED_EX = 0xC181

# still-image class requests
REQ_CANCEL = 0x64
REQ_DEVICE_RESET = 0x66
REQ_GET_DEVICE_STATUS = 0x67

VENDOR_NIKON = 0x0000000A
VENDOR_CANON = 0x0000000B
NIKON_SDRAM_HANDLE = 0xFFFF0001
IDEMPOTENT = {
    OC_GET_DEVICE_INFO,
    OC_GET_STORAGE_INFO,
    OC_GET_DEVICE_PROP_DESC,
    OC_GET_DEVICE_PROP_VALUE,
    OC_GET_STORAGE_IDS,
    OC_GET_OBJECT_HANDLES,
    OC_GET_OBJECT_INFO,
    OC_GET_OBJECT,
    OC_NIKON_GET_EVENT,
    OC_NIKON_DEVICE_READY,
    OC_CANON_GET_EVENT,
}
STILL_IMAGE_CLASS = 6


class PtpError(CameraError):
    """The device answered an operation with a response code other than OK."""

    def __init__(self, message: str, code: int) -> None:
        super().__init__(message)
        self.code = code


class PtpStall(CameraError):
    """An endpoint stalled during a transaction (cleared; the transaction is void)."""


# -- datasets --------------------------------------------------------------------------------
class Reader:
    """Little-endian PTP dataset reader (u8/u16/u32/u64, arrays, UCS-2 strings)."""

    def __init__(self, data: bytes) -> None:
        self.data = bytes(data)
        self.pos = 0

    def _take(self, fmt: str) -> Any:
        size = struct.calcsize(fmt)
        if self.pos + size > len(self.data):
            raise CameraError(f"PTP dataset truncated at byte {self.pos} (needs {size} more)")
        (value,) = struct.unpack_from(fmt, self.data, self.pos)
        self.pos += size
        return value

    def u8(self) -> int:
        return int(self._take("<B"))

    def u16(self) -> int:
        return int(self._take("<H"))

    def u32(self) -> int:
        return int(self._take("<I"))

    def u16_array(self) -> list[int]:
        return [self.u16() for _ in range(self.u32())]

    def u32_array(self) -> list[int]:
        return [self.u32() for _ in range(self.u32())]

    def string(self) -> str:
        n = self.u8()
        if n == 0:
            return ""
        raw = self.data[self.pos : self.pos + 2 * n]
        if len(raw) < 2 * n:
            raise CameraError(f"PTP string truncated at byte {self.pos}")
        self.pos += 2 * n
        # UCS-2 from the device: an unpaired surrogate is the device's fault, not a reason to fail
        return raw.decode("utf-16-le", "replace").rstrip("\x00")


def pack_string(text: str) -> bytes:
    """A PTP string: u8 character count including the terminating NUL, then UCS-2 LE."""
    if not text:
        return b"\x00"
    encoded = (text + "\x00").encode("utf-16-le")
    return struct.pack("<B", len(encoded) // 2) + encoded


def pack_u16_array(values: list[int]) -> bytes:
    return struct.pack(f"<I{len(values)}H", len(values), *values)


def pack_u32_array(values: list[int]) -> bytes:
    return struct.pack(f"<I{len(values)}I", len(values), *values)


@dataclass(frozen=True)
class DeviceInfo:
    standard_version: int
    vendor_extension_id: int
    vendor_extension_desc: str
    operations: frozenset[int]
    events: frozenset[int]
    manufacturer: str
    model: str
    device_version: str
    serial_number: str
    properties: frozenset[int] = frozenset()

    @classmethod
    def parse(cls, data: bytes) -> DeviceInfo:
        r = Reader(data)
        std = r.u16()
        vendor = r.u32()
        r.u16()  # vendor extension version
        desc = r.string()
        r.u16()  # functional mode
        ops = r.u16_array()
        events = r.u16_array()
        props = r.u16_array()
        r.u16_array()  # capture formats
        r.u16_array()  # image formats
        return cls(
            standard_version=std,
            vendor_extension_id=vendor,
            vendor_extension_desc=desc,
            operations=frozenset(ops),
            events=frozenset(events),
            manufacturer=r.string(),
            model=r.string(),
            device_version=r.string(),
            serial_number=r.string(),
            properties=frozenset(props),
        )

    def pack(self) -> bytes:
        return b"".join(
            [
                struct.pack("<HIH", self.standard_version, self.vendor_extension_id, 100),
                pack_string(self.vendor_extension_desc),
                struct.pack("<H", 0),
                pack_u16_array(sorted(self.operations)),
                pack_u16_array(sorted(self.events)),
                pack_u16_array(sorted(self.properties)),
                pack_u16_array([0x3801]),
                pack_u16_array([0x3801]),
                pack_string(self.manufacturer),
                pack_string(self.model),
                pack_string(self.device_version),
                pack_string(self.serial_number),
            ]
        )


@dataclass(frozen=True)
class ObjectInfo:
    storage_id: int
    object_format: int
    compressed_size: int
    parent: int
    filename: str
    capture_date: str

    @classmethod
    def parse(cls, data: bytes) -> ObjectInfo:
        r = Reader(data)
        storage = r.u32()
        fmt = r.u16()
        r.u16()  # protection
        size = r.u32()
        r.u16()  # thumb format
        for _ in range(6):  # thumb size/w/h, image w/h/depth
            r.u32()
        parent = r.u32()
        r.u16()  # association type
        r.u32()  # association desc
        r.u32()  # sequence number
        filename = r.string()
        capture_date = r.string()
        return cls(storage, fmt, size, parent, filename, capture_date)

    def pack(self) -> bytes:
        return b"".join(
            [
                struct.pack(
                    "<IHHIH", self.storage_id, self.object_format, 0, self.compressed_size, 0
                ),  # fmt: skip
                struct.pack("<6I", 0, 0, 0, 0, 0, 0),
                struct.pack("<IHII", self.parent, 0, 0, 0),
                pack_string(self.filename),
                pack_string(self.capture_date),
                pack_string(self.capture_date),
                pack_string(""),
            ]
        )


def pack_value(data_type: int, value: int | str) -> bytes:
    """One property value of ``data_type`` as it goes on the wire."""
    if data_type == DT_STRING:
        return pack_string(str(value))
    fmt = _DT_FORMAT.get(data_type)
    if fmt is None:
        raise CameraError(f"PTP property data type 0x{data_type:04X} is not supported")
    return struct.pack(fmt, int(value))


def read_value(r: Reader, data_type: int) -> int | str:
    if data_type == DT_STRING:
        return r.string()
    fmt = _DT_FORMAT.get(data_type)
    if fmt is None:
        raise CameraError(f"PTP property data type 0x{data_type:04X} is not supported")
    return int(r._take(fmt))


@dataclass(frozen=True)
class DevicePropDesc:
    """A device property's description (ISO 15740 5.5.2): type, current value, allowed values.

    ``form`` is ``"none"``, ``"range"`` (``values`` = min, max, step) or ``"enum"``.
    """

    code: int
    data_type: int
    writable: bool
    default: int | str
    current: int | str
    form: str = "none"
    values: tuple[int | str, ...] = ()

    @classmethod
    def parse(cls, data: bytes) -> DevicePropDesc:
        r = Reader(data)
        code = r.u16()
        data_type = r.u16()
        writable = r.u8() == 1
        default = read_value(r, data_type)
        current = read_value(r, data_type)
        form_flag = r.u8() if r.pos < len(r.data) else 0
        if form_flag == 1:
            values = tuple(read_value(r, data_type) for _ in range(3))
            return cls(code, data_type, writable, default, current, "range", values)
        if form_flag == 2:
            n = r.u16()
            values = tuple(read_value(r, data_type) for _ in range(n))
            return cls(code, data_type, writable, default, current, "enum", values)
        return cls(code, data_type, writable, default, current)

    def pack(self) -> bytes:
        out = struct.pack("<HHB", self.code, self.data_type, 1 if self.writable else 0)
        out += pack_value(self.data_type, self.default) + pack_value(self.data_type, self.current)
        if self.form == "range":
            return out + b"\x01" + b"".join(pack_value(self.data_type, v) for v in self.values)
        if self.form == "enum":
            body = b"".join(pack_value(self.data_type, v) for v in self.values)
            return out + b"\x02" + struct.pack("<H", len(self.values)) + body
        return out + b"\x00"

    def allowed(self) -> list[int | str]:
        """Every allowed value (a range enumerated; empty for a free value or a huge range)."""
        if self.form == "enum":
            return list(self.values)
        if self.form == "range" and all(isinstance(v, int) for v in self.values):
            lo, hi, step = (int(v) for v in self.values)
            if step > 0 and (hi - lo) // step <= 200:
                return list(range(lo, hi + 1, step))
        return []


@dataclass(frozen=True)
class StorageInfo:
    """A store's capacity and free space (ISO 15740 5.5.3)."""

    storage_type: int
    max_capacity: int
    free_bytes: int
    free_images: int
    description: str = ""

    @classmethod
    def parse(cls, data: bytes) -> StorageInfo:
        r = Reader(data)
        storage_type = r.u16()
        r.u16()  # filesystem type
        r.u16()  # access capability
        capacity = int(r._take("<Q"))
        free = int(r._take("<Q"))
        images = r.u32()
        return cls(storage_type, capacity, free, images, r.string())

    def pack(self) -> bytes:
        return struct.pack(
            "<HHHQQI", self.storage_type, 2, 0, self.max_capacity, self.free_bytes,
            self.free_images,
        ) + pack_string(self.description) + pack_string("")  # fmt: skip


def ptp_date_to_epoch(text: str) -> float | None:
    """``YYYYMMDDThhmmss[.s]`` (local time) as seconds since the epoch; None if unparseable."""
    try:
        base = text[:15]
        return time.mktime(time.strptime(base, "%Y%m%dT%H%M%S"))
    except (ValueError, OverflowError):
        return None
