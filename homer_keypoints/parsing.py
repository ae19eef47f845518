"""MolMo's pointing answers parsed into normalised image points, and the prompts MolMo expects.

MolMo writes points inline in its text answer as HTML-like tags, coordinates normalised to the
image size (``parse_answer`` reads both generations of the format). Pixels follow OpenCV's
convention (integer ``u`` = the centre of column ``u``): ``u = f * width - 0.5`` for a fraction
``f`` in [0, 1] (0 the left edge, 1 the right edge), and ``f = (u + 0.5) / width``.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass

# An opening tag <point ...> / <points ...> (not <pointer>, not </point>).
_TAG_START = re.compile(r"<\s*(points?)(?![\w-])", re.IGNORECASE)
# One attribute: name = "value" | 'value' | bare-value.
_ATTRIBUTE = re.compile(r"""\s*([A-Za-z_][\w-]*)\s*=\s*(?:"([^"]*)"|'([^']*)'|([^\s"'<>/]+))""", re.DOTALL)
_TAG_END = re.compile(r"\s*/?\s*>")
_NUMBER = re.compile(r"[+-]?(?:\d+(?:\.\d*)?|\.\d+)")
_INDEXED_X = re.compile(r"x(\d+)", re.IGNORECASE)
# Molmo2 coords: per image "<image> <rest>", images separated by tab : , ;
_COORDS_IMAGE = re.compile(r"(?:^|[\t:;,])\s*([0-9.]+) ([0-9. ]+)")
_COORDS_TRIPLET = re.compile(r"([0-9]+) ([0-9]+(?:\.[0-9]+)?) ([0-9]+(?:\.[0-9]+)?)")

MOLMO_PROMPT_PREFIX = "point to "
_LEADING_POINT = re.compile(r"^\s*(?:please\s+)?point\s+(?:at|to)\s+", re.IGNORECASE)
_LEADING_ARTICLE = re.compile(r"^(?:the|a|an)\s+", re.IGNORECASE)


@dataclass(frozen=True)
class AnswerPoint:
    """One point of an answer, normalised: ``x_fraction`` of the width, ``y_fraction`` of the height.

    ``image_index`` is 0-based: the image (of several given to Molmo2) the point lies in; 0
    for the single-image formats. ``label`` is the tag's ``alt`` text, else its inner text.
    """

    x_fraction: float
    y_fraction: float
    label: str = ""
    image_index: int = 0

    def to_pixel(self, width: int, height: int) -> tuple[float, float]:
        """``(u, v)`` in OpenCV pixel coordinates (integer = pixel centre), inside the image."""
        return fraction_to_pixel(self.x_fraction, width), fraction_to_pixel(self.y_fraction, height)


def fraction_to_pixel(fraction: float, size: int) -> float:
    """``fraction * size - 0.5`` clamped to ``[0, size - 1]``: OpenCV pixel coordinates."""
    return min(max(fraction * size - 0.5, 0.0), float(size - 1))


def pixel_to_percent(pixel: float, size: int) -> float:
    """The MolMo percent coordinate of a pixel position: ``100 * (pixel + 0.5) / size``."""
    return 100.0 * (pixel + 0.5) / size


def format_point_answer(x_percent: float, y_percent: float, label: str) -> str:
    """A Molmo-style single-point answer, ``<point x=".." y=".." alt="..">..</point>``."""
    safe = label.replace('"', "'").replace("<", " ").replace(">", " ")
    return f'<point x="{x_percent:.1f}" y="{y_percent:.1f}" alt="{safe}">{safe}</point>'


def parse_answer(answer: str) -> list[AnswerPoint]:
    """Every usable point in ``answer``, in the order written; never raises.

    Molmo (2024, e.g. Molmo-7B-D-0924): percent of the image width / height (0-100); a point with a
    coordinate above 100 is dropped, as Ai2's reference parser does::

        <point x="61.5" y="40.3" alt="red cube">red cube</point>
        <points x1="14.0" y1="73.2" x2="16.7" y2="63.6" alt="cups">cups</points>

    Molmo2 (``UnifiedPointFormatter`` in allenai/molmo2): ``coords`` holds, per image, the 1-based
    image index then ``point-index x y`` triplets; images are separated by a tab or ``;``;
    integers are thousandths of the image size, decimals percent::

        <points alt="red cube" coords="1 1 523 412">red cube</points>
        <points coords="1 1 120 340 2 610 300;2 1 480 512">cups</points>

    Tolerated: whitespace around ``=`` and inside tags, single or no quotes, any attribute order,
    upper-case tags, text around them, a missing closing tag. A point with coordinates missing,
    not numbers or out of range is dropped; "There are none." parses to no points.
    """
    points: list[AnswerPoint] = []
    for match in _TAG_START.finditer(answer):
        tag_name = match.group(1).lower()
        attributes, end = _read_attributes(answer, match.end())
        label = attributes.get("alt", "").strip() or _inner_text(answer, end, tag_name)
        if "coords" in attributes:
            points.extend(_molmo2_points(attributes["coords"], label))
        else:
            points.extend(_molmo1_points(attributes, label))
    return points


def _read_attributes(text: str, position: int) -> tuple[dict[str, str], int]:
    """Attributes (lower-case names; the first of a repeated name wins) and where the tag ends."""
    attributes: dict[str, str] = {}
    while True:
        attribute = _ATTRIBUTE.match(text, position)
        if attribute is None:
            break
        name = attribute.group(1).lower()
        value = next(v for v in attribute.groups()[1:] if v is not None)
        attributes.setdefault(name, value)
        position = attribute.end()
    closing = _TAG_END.match(text, position)
    return attributes, closing.end() if closing else position


def _inner_text(text: str, start: int, tag_name: str) -> str:
    closing = re.compile(rf"<\s*/\s*{tag_name}\s*>", re.IGNORECASE).search(text, start)
    if closing is None:
        return ""
    inner = text[start : closing.start()]
    return "" if "<" in inner else inner.strip()


def _percent(value: str | None) -> float | None:
    """A 0-100 coordinate as a fraction, or None when missing, not a number or out of range."""
    if value is None:
        return None
    number = _NUMBER.fullmatch(value.strip())
    if number is None:
        return None
    percent = float(number.group(0))
    if not math.isfinite(percent) or not 0.0 <= percent <= 100.0:
        return None
    return percent / 100.0


def _molmo1_points(attributes: dict[str, str], label: str) -> list[AnswerPoint]:
    pairs: list[tuple[str | None, str | None]] = []
    if "x" in attributes or "y" in attributes:
        pairs.append((attributes.get("x"), attributes.get("y")))
    indices = sorted({int(m.group(1)) for name in attributes if (m := _INDEXED_X.fullmatch(name))})
    pairs.extend((attributes.get(f"x{i}"), attributes.get(f"y{i}")) for i in indices)
    points = []
    for x_value, y_value in pairs:
        x, y = _percent(x_value), _percent(y_value)
        if x is not None and y is not None:
            points.append(AnswerPoint(x, y, label))
    return points


def _molmo2_points(coords: str, label: str) -> list[AnswerPoint]:
    points = []
    for image in _COORDS_IMAGE.finditer(coords):
        try:
            image_index = int(float(image.group(1))) - 1  # 1-based in the text
        except (ValueError, OverflowError):  # OverflowError: a number too long for a float is inf
            continue
        if image_index < 0:
            continue
        for triplet in _COORDS_TRIPLET.finditer(image.group(2)):
            x_text, y_text = triplet.group(2), triplet.group(3)
            # Integers are thousandths (the default "1000" scale); decimals are percent ("100.0").
            scale = 100.0 if "." in x_text or "." in y_text else 1000.0
            x, y = float(x_text) / scale, float(y_text) / scale
            if 0.0 <= x <= 1.0 and 0.0 <= y <= 1.0:
                points.append(AnswerPoint(x, y, label, image_index))
    return points


def object_phrase(prompt: str) -> str:
    """The object a prompt names: ``"Point to the red cube."`` -> ``"red cube"``."""
    phrase = _LEADING_POINT.sub("", prompt.strip())
    phrase = _LEADING_ARTICLE.sub("", phrase.strip())
    return phrase.strip().rstrip(".!?").strip()


def molmo_prompt(prompt: str) -> str:
    """The prompt MolMo is asked: ``"red cube"`` -> ``"point to the red cube"``; a prompt that
    already asks to point (``"Point to ..."``, ``"point at ..."``) passes unchanged."""
    prompt = prompt.strip()
    if _LEADING_POINT.match(prompt):
        return prompt
    return f"{MOLMO_PROMPT_PREFIX}the {object_phrase(prompt)}"
