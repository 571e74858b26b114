"""A small websocket client speaking viser's wire protocol, so tests drive the app as a browser does.

Server -> client frames: 8-byte msgpack size, 8-byte zstd size, zstd(msgpack {"messages": [...],
"binaryBufferLengths": [...]}) then 8-byte-aligned raw arrays that the messages point at with
{"__binary_index": i, "dtype": ...}. Client -> server: one msgpack dict per message, with "type".
The client keeps the GUI components (by label), scene nodes and notifications it has been sent.
"""

from __future__ import annotations

import threading
import time
import uuid as uuidlib
from typing import Any, Callable

import msgpack
import numpy as np
import viser
import zstandard
from websockets.sync.client import connect


def decode_frame(frame: bytes) -> list[dict]:
    raw_size = int.from_bytes(frame[0:8], "little")
    comp_size = int.from_bytes(frame[8:16], "little")
    inner = msgpack.unpackb(
        zstandard.ZstdDecompressor().decompress(frame[16 : 16 + comp_size], max_output_size=raw_size), raw=False
    )
    buffers, offset = [], 16 + comp_size
    for length in inner.get("binaryBufferLengths", ()):
        offset += (8 - offset % 8) % 8
        buffers.append(frame[offset : offset + length])
        offset += length

    def resolve(value: Any) -> Any:
        if isinstance(value, dict):
            if "__binary_index" in value and "dtype" in value:
                return np.frombuffer(buffers[value["__binary_index"]], dtype=np.dtype(value["dtype"]))
            return {k: resolve(v) for k, v in value.items()}
        if isinstance(value, list):
            return [resolve(v) for v in value]
        return value

    return [resolve(m) for m in inner["messages"]]


class ViserClient:
    """Connects to a viser server, records its state, sends GUI / pointer / camera / upload messages."""

    def __init__(self, port: int, host: str = "127.0.0.1", timeout: float = 30.0, storage: dict | None = None) -> None:
        """`storage` is the browser's localStorage; pass the same dict to a second client to
        play a reload of the same browser."""
        self.storage: dict[str, str] = {} if storage is None else storage
        self.ws = connect(f"ws://{host}:{port}", subprotocols=[f"viser-v{viser.__version__}"], max_size=None, open_timeout=timeout)
        self.gui: dict[str, dict] = {}  # uuid -> {"type", "props", "value"}
        self.scene: dict[str, dict] = {}  # name -> props
        self.notifications: list[dict] = []
        self.downloads: dict[str, bytes] = {}  # file name -> content, once every part arrived
        self._transfers: dict[str, tuple[str, int, dict[int, bytes]]] = {}
        self.commands: dict[str, dict] = {}  # uuid -> props
        self.messages = 0
        self.error: Exception | None = None
        self._cond = threading.Condition()
        self._closed = False
        self._thread = threading.Thread(target=self._recv_loop, daemon=True)
        self._thread.start()

    # ----- receiving
    def _recv_loop(self) -> None:
        try:
            while True:
                frame = self.ws.recv()
                for message in decode_frame(frame):
                    with self._cond:
                        self._apply(message)
                        self.messages += 1
                        self._cond.notify_all()
        except Exception as exc:  # noqa: BLE001 - the socket closed (or a frame we cannot read)
            self.error = exc
            with self._cond:
                self._closed = True
                self._cond.notify_all()

    def _apply(self, m: dict) -> None:
        kind = m["type"]
        if kind.startswith("Gui") and "uuid" in m and "props" in m:
            self.gui[m["uuid"]] = {"type": kind, "props": dict(m["props"]), "value": m.get("value"),
                                   "container": m.get("container_uuid")}
        elif kind == "GuiUpdateMessage" and m["uuid"] in self.gui:
            for k, v in m["updates"].items():
                if k == "value":
                    self.gui[m["uuid"]]["value"] = v
                else:
                    self.gui[m["uuid"]]["props"][k] = v
        elif kind == "GuiRemoveMessage":
            self.gui.pop(m["uuid"], None)
        elif kind == "PointCloudMessage":
            self.scene[m["name"]] = dict(m["props"])
        elif kind == "SceneNodeUpdateMessage" and m["name"] in self.scene:
            self.scene[m["name"]].update(m["updates"])
        elif kind == "RemoveSceneNodeMessage":
            self.scene.pop(m["name"], None)
        elif kind == "NotificationShowMessage":
            self.notifications.append(dict(m["props"]))
        elif kind == "RegisterCommandMessage":
            self.commands[m["uuid"]] = dict(m["props"])
        elif kind == "FileTransferStartDownload":
            self._transfers[m["transfer_uuid"]] = (m["filename"], m["part_count"], {})
        elif kind == "FileTransferPart" and m["transfer_uuid"] in self._transfers:
            name, count, parts = self._transfers[m["transfer_uuid"]]
            parts[m["part_index"]] = bytes(m["content"])
            if len(parts) == count:
                self.downloads[name] = b"".join(parts[i] for i in range(count))
                del self._transfers[m["transfer_uuid"]]
        elif kind == "LocalStorageSetItemMessage":
            self.storage[m["key"]] = m["value"]
        elif kind == "LocalStorageRemoveItemMessage":
            self.storage.pop(m["key"], None)
        elif kind == "LocalStorageGetItemRequestMessage":
            self.send({"type": "LocalStorageGetItemResponseMessage", "value": self.storage.get(m["key"]),
                       "error": None, "request_uuid": m["request_uuid"]})

    def wait(self, predicate: Callable[[], Any], timeout: float = 30.0, what: str = "condition") -> Any:
        deadline = time.monotonic() + timeout
        with self._cond:
            while True:
                result = predicate()
                if result:
                    return result
                left = deadline - time.monotonic()
                if left <= 0 or self._closed:
                    raise TimeoutError(f"timed out after {timeout:.0f} s waiting for {what}")
                self._cond.wait(min(left, 0.2))

    # ----- looking things up
    def find(self, label: str) -> str:
        """uuid of the input with this label (folders are skipped: they share names with inputs)."""
        with self._cond:
            for uid, comp in self.gui.items():
                if comp["props"].get("label") == label and comp["type"] != "GuiFolderMessage":
                    return uid
        raise KeyError(label)

    def value(self, label: str) -> Any:
        return self.gui[self.find(label)]["value"]

    def props(self, label: str) -> dict:
        return self.gui[self.find(label)]["props"]

    def texts(self) -> str:
        """All markdown and HTML content, for asserting on what the panel says."""
        with self._cond:
            return "\n".join(
                str(c["props"].get("_markdown", "") or c["props"].get("content", ""))
                for c in self.gui.values()
                if c["type"] in ("GuiMarkdownMessage", "GuiHtmlMessage")
            )

    def colors(self, name: str = "/scan") -> np.ndarray:
        with self._cond:
            return np.asarray(self.scene[name]["colors"]).reshape(-1, 3).copy()

    def points(self, name: str = "/scan") -> np.ndarray:
        with self._cond:
            return np.asarray(self.scene[name]["points"]).reshape(-1, 3).astype(np.float32)

    # ----- sending
    def send(self, message: dict) -> None:
        self.ws.send(msgpack.packb(message, use_bin_type=True))

    def set_value(self, label: str, value: Any) -> None:
        uid = self.find(label)
        with self._cond:
            self.gui[uid]["value"] = value
        self.send({"type": "GuiUpdateMessage", "uuid": uid, "updates": {"value": value}})

    def click_button(self, label: str) -> None:
        self.send({"type": "GuiUpdateMessage", "uuid": self.find(label), "updates": {"value": True}})

    def submit(self, label: str) -> None:
        """Press Enter in the text input with this label: submits the form it sits in."""
        form = self.gui[self.find(label)]["container"]
        self.send({"type": "GuiFormSubmitMessage", "uuid": form})

    def trigger_command(self, label: str) -> None:
        uid = next(u for u, p in self.commands.items() if p.get("label") == label)
        self.send({"type": "CommandTriggerMessage", "uuid": uid})

    def camera(self, position, look_at, up=(0.0, 1.0, 0.0), fov: float = np.deg2rad(60), width: int = 800, height: int = 800) -> np.ndarray:
        """Report a camera pose like the browser does; returns the camera-to-world wxyz it sent."""
        position, look_at, up = (np.asarray(v, dtype=np.float64) for v in (position, look_at, up))
        z = look_at - position
        z /= np.linalg.norm(z)
        x = np.cross(z, up)  # OpenCV camera axes: x right, y down, z forward
        x /= np.linalg.norm(x)
        y = np.cross(z, x)
        rot = np.stack([x, y, z], axis=1)
        wxyz = _quat(rot)
        self.send(
            {
                "type": "ViewerCameraMessage",
                "wxyz": list(map(float, wxyz)),
                "position": list(map(float, position)),
                "fov": float(fov),
                "near": 0.01,
                "far": 100.0,
                "image_height": height,
                "image_width": width,
                "look_at": list(map(float, look_at)),
                "up_direction": list(map(float, up)),
            }
        )
        return wxyz

    def click_scene(self, origin, direction, modifier: str | None = None) -> None:
        self.send(
            {
                "type": "ScenePointerMessage",
                "event_type": "click",
                "ray_origin": list(map(float, origin)),
                "ray_direction": list(map(float, direction)),
                "screen_pos": [[0.5, 0.5]],
                "modifier": modifier,
            }
        )

    def rect_select(self, screen_min, screen_max, modifier: str | None = "shift") -> None:
        self.send(
            {
                "type": "ScenePointerMessage",
                "event_type": "rect-select",
                "ray_origin": None,
                "ray_direction": None,
                "screen_pos": [list(map(float, screen_min)), list(map(float, screen_max))],
                "modifier": modifier,
            }
        )

    def upload(self, label: str, filename: str, content: bytes, chunk: int = 512 * 1024) -> None:
        uid, transfer = self.find(label), uuidlib.uuid4().hex
        parts = [content[i : i + chunk] for i in range(0, len(content), chunk)]
        self.send(
            {
                "type": "FileTransferStartUpload",
                "source_component_uuid": uid,
                "transfer_uuid": transfer,
                "filename": filename,
                "mime_type": "application/octet-stream",
                "part_count": len(parts),
                "size_bytes": len(content),
            }
        )
        for i, part in enumerate(parts):
            self.send(
                {"type": "FileTransferPart", "source_component_uuid": uid, "transfer_uuid": transfer, "part_index": i, "content": part}
            )

    def close(self) -> None:
        self.ws.close()


def _quat(r: np.ndarray) -> np.ndarray:
    """wxyz of a rotation matrix."""
    w = np.sqrt(max(0.0, 1 + r[0, 0] + r[1, 1] + r[2, 2])) / 2
    x = np.sqrt(max(0.0, 1 + r[0, 0] - r[1, 1] - r[2, 2])) / 2
    y = np.sqrt(max(0.0, 1 - r[0, 0] + r[1, 1] - r[2, 2])) / 2
    z = np.sqrt(max(0.0, 1 - r[0, 0] - r[1, 1] + r[2, 2])) / 2
    x = np.copysign(x, r[2, 1] - r[1, 2])
    y = np.copysign(y, r[0, 2] - r[2, 0])
    z = np.copysign(z, r[1, 0] - r[0, 1])
    return np.array([w, x, y, z])
