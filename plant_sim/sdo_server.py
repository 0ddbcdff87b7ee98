"""The HIL nodes' object dictionaries and their CiA 301 SDO server.

:class:`ObjectStore` holds one node's values, typed by its EDS (parsed by the ``canopen``
library, so the schema is the master's); :class:`SdoServer` answers expedited downloads and
expedited and segmented uploads, written from CiA 301 rather than borrowed from ``canopen``,
so the interop tests, which use the ``canopen`` client, compare two implementations.
"""

from __future__ import annotations

import struct
from typing import Callable

# CiA 301 SDO abort codes (Table 22) used by this server.
ABORT_TOGGLE = 0x05030000
ABORT_COMMAND = 0x05040001
ABORT_WRITE_RO = 0x06010002
ABORT_READ_WO = 0x06010001
ABORT_NO_OBJECT = 0x06020000
ABORT_LENGTH = 0x06070010
ABORT_NO_SUBINDEX = 0x06090011
ABORT_VALUE_HIGH = 0x06090031
ABORT_VALUE_LOW = 0x06090032
ABORT_GENERAL = 0x08000000
ABORT_STATE = 0x08000022  # data cannot be transferred because of the present device state

_SDO_HEADER = struct.Struct("<BHB")
_SDO_EXPEDITED = struct.Struct("<BHB4s")
_SDO_ABORT = struct.Struct("<BHBI")
_U32 = struct.Struct("<I")


class SdoAbort(Exception):
    """An SDO request the server refuses, with its CiA 301 abort code."""

    def __init__(self, code: int, why: str = ""):
        super().__init__(f"SDO abort 0x{code:08X} {why}")
        self.code = code


class ObjectStore:
    """Values of one node's object dictionary, typed by its EDS.

    ``on_write[(index, sub)]`` callbacks validate and apply a write (they may raise
    :class:`SdoAbort`); ``on_read[(index, sub)]`` callbacks produce live values.
    """

    def __init__(self, eds_path, node_id: int):
        import canopen

        self.od = canopen.import_od(str(eds_path), node_id)
        self.node_id = node_id
        self.vars: dict[tuple[int, int], object] = {}
        for obj in self.od.values():
            if hasattr(obj, "subindices"):
                for sub, var in obj.subindices.items():
                    self.vars[(obj.index, sub)] = var
            else:
                self.vars[(obj.index, 0)] = obj
        self.values: dict[tuple[int, int], object] = {}
        self.on_write: dict[tuple[int, int], Callable[[object], None]] = {}
        self.on_read: dict[tuple[int, int], Callable[[], object]] = {}
        self.reset(0x0000, 0xFFFF)

    def reset(self, lo: int, hi: int) -> None:
        """Restore the EDS defaults of the objects in [lo, hi] (CiA 301 reset communication: 0x1000..0x1FFF)."""
        for key, var in self.vars.items():
            if lo <= key[0] <= hi:
                self.values[key] = var.default if var.default is not None else (
                    "" if var.data_type == 0x0009 else 0)

    def var(self, index: int, sub: int):
        v = self.vars.get((index, sub))
        if v is None:
            raise SdoAbort(ABORT_NO_SUBINDEX if any(k[0] == index for k in self.vars) else ABORT_NO_OBJECT)
        return v

    def get(self, index: int, sub: int = 0):
        cb = self.on_read.get((index, sub))
        return cb() if cb else self.values[(index, sub)]

    def set(self, index: int, sub: int, value, check: bool = True) -> None:
        """Write a value (with the same checks and callbacks as an SDO download)."""
        var = self.var(index, sub)
        if check:
            if var.access_type in ("ro", "const"):
                raise SdoAbort(ABORT_WRITE_RO)
            if isinstance(value, int):
                if var.max is not None and value > var.max:
                    raise SdoAbort(ABORT_VALUE_HIGH)
                if var.min is not None and value < var.min:
                    raise SdoAbort(ABORT_VALUE_LOW)
        cb = self.on_write.get((index, sub))
        if cb:
            cb(value)
        self.values[(index, sub)] = value

    def read_bytes(self, index: int, sub: int) -> bytes:
        var = self.var(index, sub)
        if var.access_type == "wo":
            raise SdoAbort(ABORT_READ_WO)
        return var.encode_raw(self.get(index, sub))

    def write_bytes(self, index: int, sub: int, data: bytes) -> None:
        var = self.var(index, sub)
        if var.fixed_size and len(data) != len(var) // 8:
            raise SdoAbort(ABORT_LENGTH, f"{len(data)} bytes for a {len(var)}-bit object")
        self.set(index, sub, var.decode_raw(data))


class SdoServer:
    """CiA 301 SDO server: expedited download, expedited and segmented upload."""

    def __init__(self, store: ObjectStore):
        self.store = store
        self._upload: bytes | None = None
        self._upload_pos = 0
        self._toggle = 0
        self._mux = (0, 0)

    def handle(self, req: bytes) -> bytes:
        """The 8-byte response to an 8-byte request."""
        if len(req) != 8:
            return self._abort(0, 0, ABORT_COMMAND)
        ccs = req[0] >> 5
        index, sub = struct.unpack_from("<HB", req, 1)
        try:
            if ccs == 1:    # initiate download
                return self._download(req, index, sub)
            if ccs == 2:    # initiate upload
                return self._initiate_upload(index, sub)
            if ccs == 3:    # upload segment
                return self._upload_segment(req)
            if ccs == 4:    # abort from the client
                self._upload = None
                return b""
            return self._abort(index, sub, ABORT_COMMAND)
        except SdoAbort as exc:
            self._upload = None
            return self._abort(*((index, sub) if ccs != 3 else self._mux), exc.code)

    def _download(self, req: bytes, index: int, sub: int) -> bytes:
        cmd = req[0]
        if not cmd & 0x02:  # segmented download: every writable object here is <= 4 bytes
            raise SdoAbort(ABORT_COMMAND, "segmented download not supported")
        n = 4 - ((cmd >> 2) & 0x3) if cmd & 0x01 else 4
        self.store.write_bytes(index, sub, bytes(req[4:4 + n]))
        return _SDO_EXPEDITED.pack(0x60, index, sub, b"\0\0\0\0")

    def _initiate_upload(self, index: int, sub: int) -> bytes:
        data = self.store.read_bytes(index, sub)
        if len(data) <= 4:
            cmd = 0x43 | ((4 - len(data)) << 2)
            return _SDO_EXPEDITED.pack(cmd, index, sub, data.ljust(4, b"\0"))
        self._upload, self._upload_pos, self._toggle, self._mux = data, 0, 0, (index, sub)
        return _SDO_EXPEDITED.pack(0x41, index, sub, _U32.pack(len(data)))

    def _upload_segment(self, req: bytes) -> bytes:
        if self._upload is None:
            raise SdoAbort(ABORT_COMMAND, "no upload in progress")
        toggle = (req[0] >> 4) & 1
        if toggle != self._toggle:
            raise SdoAbort(ABORT_TOGGLE)
        chunk = self._upload[self._upload_pos:self._upload_pos + 7]
        self._upload_pos += len(chunk)
        last = self._upload_pos >= len(self._upload)
        cmd = (toggle << 4) | ((7 - len(chunk)) << 1) | (1 if last else 0)
        self._toggle ^= 1
        if last:
            self._upload = None
        return bytes([cmd]) + chunk.ljust(7, b"\0")

    @staticmethod
    def _abort(index: int, sub: int, code: int) -> bytes:
        return _SDO_ABORT.pack(0x80, index, sub, code)
