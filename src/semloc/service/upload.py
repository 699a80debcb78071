"""Bounded multipart uploads for the localization service.

The request body is parsed as it streams in (python-multipart's push parser): the ``image`` part goes
straight into a file in the service's temporary area and the other fields into small in-memory
buffers. The size limit is enforced on the bytes received so far, so an oversized upload is refused
(413) without ever being held in full, in memory or on disk. An uploaded image is then checked
(:func:`check_image`): a file that is not an image gives 415, one that cannot be decoded, is truncated
or too small gives 422.
"""

from __future__ import annotations

import os
import re
import uuid
from collections.abc import AsyncIterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, TYPE_CHECKING

from PIL import Image, UnidentifiedImageError
from python_multipart import MultipartParser
from python_multipart.exceptions import MultipartParseError
from python_multipart.multipart import parse_options_header
from starlette.requests import ClientDisconnect

from semloc.errors import SemlocError

if TYPE_CHECKING:
    from python_multipart.multipart import MultipartCallbacks

#: the multipart field that carries the photo
IMAGE_FIELD = "image"
#: the text fields read (others are skipped, counted against the body limit only)
TEXT_FIELDS = ("intrinsics", "name", "camera", "picture", "normalize")
#: the largest text form field (the intrinsics JSON)
MAX_FIELD_BYTES = 64 * 1024
#: room for the multipart boundaries and part headers on top of the image size limit
MULTIPART_OVERHEAD = MAX_FIELD_BYTES + 16 * 1024
#: image formats the service accepts (what semloc.io.images reads)
ACCEPTED_FORMATS = ("JPEG", "PNG", "TIFF", "BMP", "PPM", "MPO", "WEBP")
#: the smallest image side localization is attempted on
MIN_IMAGE_SIDE = 32
#: the largest image (pixels) decoded: a guard against decompression bombs
MAX_IMAGE_PIXELS = 80_000_000


class UploadError(SemlocError):
    """A request the service refuses; ``status`` is the HTTP status code, the message one line."""

    def __init__(self, status: int, message: str):
        self.status = status
        super().__init__(" ".join(message.split()))


@dataclass
class Upload:
    """A parsed ``POST /localize`` body: the image file (in the temp area) and the text fields."""

    image_path: Path | None = None
    image_bytes: int = 0
    filename: str = ""
    content_type: str = ""
    fields: dict[str, str] = field(default_factory=dict)
    skipped: list[str] = field(default_factory=list)  # names of the form fields not read


def safe_name(filename: str, fallback: str = "upload") -> str:
    """A client's file name reduced to a harmless base name (used as the record's ``name``)."""
    base = filename.replace("\\", "/").rsplit("/", 1)[-1]
    base = re.sub(r"[^A-Za-z0-9._ -]", "_", base).strip(" .")
    return base[:200] or fallback


def _human(n: int) -> str:
    if n >= 1024 * 1024:
        return f"{n / (1024 * 1024):.1f} MiB"
    if n >= 1024:
        return f"{n / 1024:.1f} KiB"
    return f"{n} bytes"


class _FormCollector:
    """python-multipart callbacks that route each part to a file or a bounded buffer."""

    def __init__(self, temp_dir: Path, max_image_bytes: int):
        self.temp_dir = temp_dir
        self.max_image_bytes = max_image_bytes
        self.upload = Upload()
        self._header_field = bytearray()
        self._header_value = bytearray()
        self._headers: dict[str, bytes] = {}
        self._name = ""
        self._file: IO[bytes] | None = None
        self._buffer: bytearray | None = None
        self._part_bytes = 0
        self.error: UploadError | None = None

    # -- callbacks ---------------------------------------------------------------------------
    def on_part_begin(self) -> None:
        self._headers = {}
        self._name = ""
        self._part_bytes = 0
        self._buffer = None

    def on_header_field(self, data: bytes, start: int, end: int) -> None:
        self._header_field += data[start:end]

    def on_header_value(self, data: bytes, start: int, end: int) -> None:
        self._header_value += data[start:end]

    def on_header_end(self) -> None:
        self._headers[bytes(self._header_field).decode("latin-1").lower()] = bytes(self._header_value)
        self._header_field.clear()
        self._header_value.clear()

    def on_headers_finished(self) -> None:
        _, options = parse_options_header(self._headers.get("content-disposition", b""))
        self._name = options.get(b"name", b"").decode("utf-8", "replace")
        if self._name == IMAGE_FIELD:
            if self.upload.image_path is not None:
                self._fail(422, f"more than one '{IMAGE_FIELD}' part in the form")
                return
            filename = options.get(b"filename", b"").decode("utf-8", "replace")
            self.upload.filename = safe_name(filename)
            self.upload.content_type = self._headers.get("content-type", b"").decode("latin-1")
            suffix = Path(self.upload.filename).suffix.lower()
            suffix = suffix if re.fullmatch(r"\.[a-z0-9]{1,5}", suffix) else ""
            path = self.temp_dir / f"upload-{uuid.uuid4().hex}{suffix}"
            self.upload.image_path = path
            self._file = open(path, "xb")  # noqa: SIM115 - closed in on_part_end / close()
        elif self._name in self.upload.fields:
            self._fail(422, f"more than one '{self._name}' field in the form")
        elif self._name in TEXT_FIELDS:
            self._buffer = bytearray()
        else:
            self.upload.skipped.append(self._name)

    def on_part_data(self, data: bytes, start: int, end: int) -> None:
        if self.error is not None:
            return
        n = end - start
        self._part_bytes += n
        if self._file is not None:
            if self._part_bytes > self.max_image_bytes:
                self._fail(413, f"upload too large: more than {_human(self.max_image_bytes)} (the service's limit)")
                return
            self._file.write(data[start:end])
        elif self._buffer is not None:
            if self._part_bytes > MAX_FIELD_BYTES:
                self._fail(413, f"form field '{self._name}' too large: more than {_human(MAX_FIELD_BYTES)}")
                return
            self._buffer += data[start:end]

    def on_part_end(self) -> None:
        if self._file is not None:
            self._file.close()
            self._file = None
            self.upload.image_bytes = self._part_bytes
        elif self._buffer is not None:
            if self._name:
                self.upload.fields[self._name] = bytes(self._buffer).decode("utf-8", "replace")
            self._buffer = None

    # -- helpers -----------------------------------------------------------------------------
    def _fail(self, status: int, message: str) -> None:
        if self.error is None:
            self.error = UploadError(status, message)
        self.close()

    def close(self) -> None:
        if self._file is not None:
            self._file.close()
            self._file = None
        self._buffer = None

    def callbacks(self) -> MultipartCallbacks:
        return {
            "on_part_begin": self.on_part_begin,
            "on_part_data": self.on_part_data,
            "on_part_end": self.on_part_end,
            "on_header_field": self.on_header_field,
            "on_header_value": self.on_header_value,
            "on_header_end": self.on_header_end,
            "on_headers_finished": self.on_headers_finished,
        }


async def read_multipart(
    headers: dict[str, str],
    stream: AsyncIterator[bytes],
    temp_dir: Path,
    max_image_bytes: int,
) -> Upload:
    """Parse a multipart body from ``stream`` within the limits; raise :class:`UploadError` otherwise.

    ``headers`` are the request headers (lower-case keys). On an error every file this call wrote is
    removed before raising; on success the caller owns ``Upload.image_path``.
    """
    ctype, options = parse_options_header(headers.get("content-type", ""))
    if ctype != b"multipart/form-data":
        shown = ctype.decode("latin-1") or "none"
        raise UploadError(415, f"expected a multipart/form-data body with an '{IMAGE_FIELD}' file (got {shown})")
    boundary = options.get(b"boundary")
    if not boundary:
        raise UploadError(422, "multipart/form-data body without a boundary")
    max_body = max_image_bytes + MULTIPART_OVERHEAD
    length = headers.get("content-length")
    if length is not None and length.isdigit() and int(length) > max_body:
        raise UploadError(
            413, f"upload too large: {_human(int(length))} (the limit is {_human(max_image_bytes)} per image)"
        )
    collector = _FormCollector(temp_dir, max_image_bytes)
    parser = MultipartParser(boundary, collector.callbacks())
    received = 0
    try:
        async for chunk in stream:
            received += len(chunk)
            if received > max_body:
                collector._fail(413, f"upload too large: more than {_human(max_image_bytes)} (the service's limit)")
            if collector.error is not None:
                break
            parser.write(chunk)
            if collector.error is not None:
                break
        else:
            parser.finalize()
    except MultipartParseError as err:
        collector._fail(422, f"malformed multipart body: {err}")
    except ClientDisconnect:
        collector._fail(400, "the client disconnected during the upload")
    finally:
        collector.close()
    upload = collector.upload
    if collector.error is None and upload.image_path is None:
        got = f"; got field(s) {', '.join(repr(n) for n in upload.skipped)}" if upload.skipped else ""
        collector.error = UploadError(422, f"missing form field '{IMAGE_FIELD}' (the photo file){got}")
    if collector.error is None and upload.image_bytes == 0:
        collector.error = UploadError(422, f"the '{IMAGE_FIELD}' file is empty")
    if collector.error is not None:
        discard(upload)
        raise collector.error
    return upload


def discard(upload: Upload) -> None:
    """Remove an upload's file from the temp area (if any)."""
    if upload.image_path is not None:
        try:
            os.unlink(upload.image_path)
        except FileNotFoundError:
            pass


def check_image(path: Path, shown_name: str) -> tuple[int, int]:
    """Decode the uploaded file once to check it; (width, height) after EXIF orientation.

    415: not an image format semloc reads. 422: undecodable, truncated, too small or too large.
    """
    try:
        with Image.open(path) as img:
            fmt = img.format or "unknown"
            width, height = img.size
            if fmt not in ACCEPTED_FORMATS:
                raise UploadError(415, f"{shown_name}: {fmt} images are not accepted (use JPEG, PNG, TIFF or BMP)")
            if width * height > MAX_IMAGE_PIXELS:
                raise UploadError(
                    422, f"{shown_name}: image is {width}×{height} px, more than {MAX_IMAGE_PIXELS // 1_000_000} MP"
                )
            if min(width, height) < MIN_IMAGE_SIDE:
                raise UploadError(
                    422,
                    f"{shown_name}: image is {width}×{height} px; at least {MIN_IMAGE_SIDE}×{MIN_IMAGE_SIDE} px needed",
                )
            try:
                img.load()
            except (OSError, SyntaxError, ValueError) as err:
                raise UploadError(422, f"{shown_name}: cannot decode the {fmt} image: {err}") from err
            orientation = img.getexif().get(0x0112, 1)
    except UnidentifiedImageError as err:
        raise UploadError(415, f"{shown_name}: not an image (no JPEG, PNG, TIFF or BMP content)") from err
    except Image.DecompressionBombError as err:
        raise UploadError(422, f"{shown_name}: image too large to decode: {err}") from err
    except OSError as err:
        raise UploadError(422, f"{shown_name}: cannot read the image: {err}") from err
    return (height, width) if orientation in (5, 6, 7, 8) else (width, height)
