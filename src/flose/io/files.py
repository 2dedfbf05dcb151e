"""Small, careful file I/O: JSON and images with one-line errors, atomic writes."""

from __future__ import annotations

import json
import os
import struct
import zlib
import tempfile
from pathlib import Path

import numpy as np

from flose.errors import FloseInputError


def read_json(path: str | Path, what: str = "JSON file"):
    path = Path(path)
    if not path.is_file():
        raise FloseInputError(path, f"{what} not found", "check the dataset root and split names")
    try:
        with open(path, "r", encoding="utf-8") as f:
            return json.load(f)
    except json.JSONDecodeError as exc:
        raise FloseInputError(path, f"malformed JSON at line {exc.lineno} col {exc.colno}: {exc.msg}", "fix or regenerate the file") from None
    except UnicodeDecodeError:
        raise FloseInputError(path, "not a UTF-8 text file", "is this really a JSON file?") from None


_UMASK = os.umask(0)
os.umask(_UMASK)


def atomic_write_bytes(path: str | Path, data: bytes, fsync: bool = True) -> None:
    """Write ``data`` to ``path`` via a temporary file in the same folder and ``os.replace``: readers see the old
    file or the new one, never half of one. The one atomic writer of the package. ``fsync``: flush the data to disk
    before the rename, so a crash cannot leave an empty file under the final name (off only for bulk files that
    can be regenerated, such as rendered dataset images)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix="." + path.name + ".", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            if fsync:
                f.flush()
                os.fsync(f.fileno())
        os.chmod(tmp, 0o666 & ~_UMASK)  # mkstemp creates 0600; give the file the permissions open() would
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def check_writable(path: str | Path, what: str = "output file") -> Path:
    """Fail early, before any work, when ``path`` cannot be written as a file: it is a folder, or a parent is a
    file, or the nearest existing parent is not writable. Returns the path."""
    path = Path(path)
    if path.is_dir():
        raise FloseInputError(path, f"{what} is a folder", "pass a file name, e.g. results/flose_lmo-test.csv")
    parent = path.parent
    while not parent.exists():
        parent = parent.parent
    if not parent.is_dir():
        raise FloseInputError(path, f"{what} lies under {parent}, which is a file", "pass a path inside a folder")
    if not os.access(parent, os.W_OK):
        raise FloseInputError(path, f"{parent} is not writable", "pass an output path in a folder you can write to")
    return path


def _to_jsonable(o):
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, (np.floating,)):
        return float(o)
    raise TypeError(f"not JSON serialisable: {type(o)}")


def write_json(path: str | Path, obj, indent: int | None = 2) -> None:
    atomic_write_bytes(path, json.dumps(obj, indent=indent, default=_to_jsonable).encode("utf-8"))


def encode_png(img: np.ndarray, level: int = 6) -> bytes:
    """Encode a PNG: uint8 (H, W) grey, uint8 (H, W, 3) RGB, uint16 (H, W) grey, or bool -> 0/255.

    A minimal encoder (one IDAT, the "Sub" filter on every row, zlib ``level``): one fixed filter instead of
    PIL's adaptive choice per row makes it faster (docs/speed.md#other-commands), and ``zlib.compress``
    releases the GIL, so the writer threads overlap with rendering. Standard PNG: PIL reads it back bit-exactly (``I;16``, ``L``, ``RGB``).
    """
    img = np.asarray(img)
    if img.dtype == np.bool_:
        img = img.astype(np.uint8) * np.uint8(255)
    if img.ndim == 2 and img.dtype == np.uint16:
        color, bits, bpp, data = 0, 16, 2, img.astype(">u2")
    elif img.ndim == 2 and img.dtype == np.uint8:
        color, bits, bpp, data = 0, 8, 1, img
    elif img.ndim == 3 and img.shape[2] == 3 and img.dtype == np.uint8:
        color, bits, bpp, data = 2, 8, 3, img
    else:
        raise ValueError(f"cannot encode a {img.dtype} array of shape {img.shape} as PNG")
    H, W = img.shape[:2]
    raw = np.ascontiguousarray(data).view(np.uint8).reshape(H, -1)
    rows = np.empty((H, raw.shape[1] + 1), dtype=np.uint8)
    rows[:, 0] = 1  # filter type Sub: byte - byte bpp to the left (mod 256)
    rows[:, 1:1 + bpp] = raw[:, :bpp]
    np.subtract(raw[:, bpp:], raw[:, :-bpp], out=rows[:, 1 + bpp:])

    def chunk(tag: bytes, payload: bytes) -> bytes:
        return struct.pack(">I", len(payload)) + tag + payload + struct.pack(">I", zlib.crc32(tag + payload) & 0xFFFFFFFF)

    ihdr = struct.pack(">IIBBBBB", W, H, bits, color, 0, 0, 0)
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(rows.tobytes(), level))
            + chunk(b"IEND", b""))



def write_png(path: str | Path, img: np.ndarray, level: int = 6) -> None:
    """Write a uint8 (H,W)/(H,W,3), uint16 (H,W) or bool PNG atomically (zlib ``level``)."""
    img = np.asarray(img)
    if img.dtype not in (np.uint8, np.uint16, np.bool_):
        img = np.clip(img, 0, 255).astype(np.uint8)
    atomic_write_bytes(path, encode_png(img, level))


def write_jpg(path: str | Path, img: np.ndarray, quality: int = 95) -> None:
    import io

    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(np.asarray(img, dtype=np.uint8)).save(buf, format="JPEG", quality=quality)
    atomic_write_bytes(path, buf.getvalue())


def _one_line(exc: BaseException) -> str:
    """A library exception's message on one line, at most 160 characters."""
    return (" ".join(str(exc).split()) or type(exc).__name__)[:160]


def read_image(path: str | Path, what: str = "image") -> np.ndarray:
    from PIL import Image, UnidentifiedImageError

    path = Path(path)
    if not path.is_file():
        raise FloseInputError(path, f"{what} not found", "check the file name (BOP: 6-digit image id)")
    try:
        with Image.open(path) as im:
            im.load()
            return np.array(im)
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError, EOFError, struct.error, zlib.error,
            Image.DecompressionBombError, MemoryError) as exc:  # what PIL raises for corrupt files
        raise FloseInputError(path, f"cannot read {what} ({_one_line(exc)})", "re-export it as PNG/JPG") from None


def read_rgb(path: str | Path) -> np.ndarray:
    """(H,W,3) uint8 RGB (grey images are replicated to 3 channels, alpha dropped)."""
    img = read_image(path, "RGB image")
    if img.ndim == 2:
        img = np.repeat(img[..., None], 3, axis=2)
    if img.dtype != np.uint8:
        if img.dtype == np.uint16:
            img = (img / 257).astype(np.uint8)
        else:
            raise FloseInputError(path, f"RGB image has dtype {img.dtype}", "save it as 8-bit RGB")
    return np.ascontiguousarray(img[..., :3])


def read_depth(path: str | Path, depth_scale: float) -> np.ndarray:
    """(H,W) float32 depth in mm from a 16-bit PNG: ``png * depth_scale`` (0 stays 0 = missing)."""
    from PIL import Image

    path = Path(path)
    if not path.is_file():
        raise FloseInputError(path, "depth image not found", "BOP stores depth as depth/IMID.png (16-bit)")
    try:
        with Image.open(path) as im:
            mode = im.mode
            im.load()
            arr = np.array(im)
    except (OSError, SyntaxError, ValueError, EOFError, struct.error, zlib.error, Image.DecompressionBombError,
            MemoryError) as exc:  # what PIL raises for corrupt files
        raise FloseInputError(path, f"cannot read depth image ({_one_line(exc)})", "re-export it as a 16-bit PNG") from None
    if arr.ndim != 2 or arr.dtype not in (np.uint16, np.int32, np.int16) or mode not in ("I;16", "I;16B", "I", "I;16L"):
        raise FloseInputError(path, f"depth PNG is not single-channel 16-bit (mode {mode}, dtype {arr.dtype}, shape {arr.shape})",
                              "save depth as uint16 PNG; depth_mm = png * depth_scale")
    if arr.dtype != np.uint16 and (arr.min() < 0 or arr.max() > 65535):
        raise FloseInputError(path, "depth values outside uint16 range", "save depth as uint16 PNG")
    return arr.astype(np.float32) * np.float32(depth_scale)


def read_mask(path: str | Path, shape: tuple[int, int] | None = None) -> np.ndarray:
    """(H,W) bool mask from an 8-bit PNG (any non-zero value is inside)."""
    m = read_image(path, "mask")
    if m.ndim == 3:
        m = m[..., 0]
    if shape is not None and m.shape != tuple(shape):
        raise FloseInputError(path, f"mask shape {m.shape} differs from image shape {tuple(shape)}", "masks must be full-image PNGs")
    return m > 0
