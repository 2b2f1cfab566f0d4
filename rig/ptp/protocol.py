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
OC_GET_OBJECT_HANDLES = 0x1007
OC_GET_OBJECT_INFO = 0x1008
OC_GET_OBJECT = 0x1009
OC_INITIATE_CAPTURE = 0x100E
OC_NIKON_CAPTURE_SDRAM = 0x90C0
OC_NIKON_GET_EVENT = 0x90C7
OC_NIKON_DEVICE_READY = 0x90C8
OC_CANON_REMOTE_RELEASE = 0x910F
OC_CANON_SET_REMOTE_MODE = 0x9114
OC_CANON_SET_EVENT_MODE = 0x9115
OC_CANON_GET_EVENT = 0x9116
OC_CANON_REMOTE_RELEASE_ON = 0x9128
OC_CANON_REMOTE_RELEASE_OFF = 0x9129

# response codes
RC_OK = 0x2001
RC_GENERAL_ERROR = 0x2002
RC_SESSION_NOT_OPEN = 0x2003
RC_OPERATION_NOT_SUPPORTED = 0x2005
RC_INVALID_OBJECT_HANDLE = 0x2009
RC_STORE_FULL = 0x200C
RC_DEVICE_BUSY = 0x2019
RC_SESSION_ALREADY_OPEN = 0x201E

# event codes
EC_OBJECT_ADDED = 0x4002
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
        return raw.decode("utf-16-le").rstrip("\x00")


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
        r.u16_array()  # device properties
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
        )

    def pack(self) -> bytes:
        return b"".join(
            [
                struct.pack("<HIH", self.standard_version, self.vendor_extension_id, 100),
                pack_string(self.vendor_extension_desc),
                struct.pack("<H", 0),
                pack_u16_array(sorted(self.operations)),
                pack_u16_array(sorted(self.events)),
                pack_u16_array([]),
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


def ptp_date_to_epoch(text: str) -> float | None:
    """``YYYYMMDDThhmmss[.s]`` (local time) as seconds since the epoch; None if unparseable."""
    try:
        base = text[:15]
        return time.mktime(time.strptime(base, "%Y%m%dT%H%M%S"))
    except (ValueError, OverflowError):
        return None
