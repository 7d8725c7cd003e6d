"""Image encoding and the assessment layout (the active views side by side with labels and an id-colour legend).

Encoding is deterministic: the same pixels give the same PNG bytes, which response caching and replay rely on.
"""

from __future__ import annotations

import cv2
import numpy as np

from shared import palette
from shared.errors import MessageError
from shared.messages import SceneSpec

# No row filter: a render is flat colour regions and antialiased lines, which zlib packs as well unfiltered (66 kB
# for a 640x480 view against 77 kB with libpng's adaptive filters), and choosing the filters cost two thirds of the
# encoding (9.1 ms a view here, 3.2 ms without).
PNG_PARAMS = [cv2.IMWRITE_PNG_COMPRESSION, 1, cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_NONE]


def set_of_marks(scene: SceneSpec) -> list[tuple[int, str, str]]:
    """Set-of-Mark numbering of a scene: (number, body name, label) for every movable (task-relevant) body.

    The render farm draws these numbers; prompts name the same list (``TaskContext.marks``, from
    ``SceneSpec.marks``) so that a number means an object to the model.
    """
    return scene.marks()


def encode_png(rgb: np.ndarray) -> bytes:
    ok, buffer = cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), PNG_PARAMS)
    if not ok:
        raise RuntimeError("PNG encoding failed")
    return buffer.tobytes()


def decode_png(data: bytes) -> np.ndarray:
    """RGB uint8 array from PNG/JPEG bytes; ``MessageError`` when the bytes are not an image."""
    array = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_COLOR)
    if array is None:
        raise MessageError("image bytes do not decode as PNG or JPEG")
    return cv2.cvtColor(array, cv2.COLOR_BGR2RGB)


def put_label(
    image: np.ndarray, text: str, origin: tuple[int, int], rgb: tuple[int, int, int], scale: float = 0.55
) -> None:
    """Text with a dark outline so it reads on any background (image is RGB, drawn in place)."""
    x, y = origin
    cv2.putText(image, text, (x, y), cv2.FONT_HERSHEY_SIMPLEX, scale, (20, 20, 20), 4, cv2.LINE_AA)
    cv2.putText(image, text, (x, y), cv2.FONT_HERSHEY_SIMPLEX, scale, rgb, 2, cv2.LINE_AA)


def compose_layout(images: list[np.ndarray], view_ids: list[int], candidate_ids: list[int]) -> np.ndarray:
    """The assessment prompt image: views left to right under 'View k' banners, a legend row below."""
    height = max(img.shape[0] for img in images)
    banner, legend_height = 28, 34
    tiles = []
    for img, view in zip(images, view_ids, strict=True):
        tile = np.full((height + banner, img.shape[1], 3), 255, dtype=np.uint8)
        tile[banner : banner + img.shape[0]] = img
        cv2.putText(tile, f"View {view}", (8, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (0, 0, 0), 2, cv2.LINE_AA)
        tiles.append(tile)
        tiles.append(np.full((height + banner, 4, 3), 40, dtype=np.uint8))
    row = np.hstack(tiles[:-1])
    legend = np.full((legend_height, row.shape[1], 3), 255, dtype=np.uint8)
    x = 8
    for cid in candidate_ids:
        rgb = palette.colour_rgb(cid)
        cv2.rectangle(legend, (x, 9), (x + 16, 25), rgb, -1)
        text = f"{palette.label(cid)} {palette.colour_name(cid)}"
        cv2.putText(legend, text, (x + 22, 23), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
        x += 30 + 9 * len(text)
    return np.vstack([row, legend])
