"""homer_keypoints.parsing: MolMo's answer formats, on answers seen in the wild and on garbage."""

from __future__ import annotations

import pytest

from homer_keypoints.parsing import (
    AnswerPoint,
    format_point_answer,
    fraction_to_pixel,
    molmo_prompt,
    object_phrase,
    parse_answer,
    pixel_to_percent,
)


def _xy(points: list[AnswerPoint]) -> list[tuple[float, float]]:
    return [(round(p.x_fraction * 100, 4), round(p.y_fraction * 100, 4)) for p in points]


# --------------------------------------------------------------------------- Molmo (0-100)

# Answers quoted from a public GitHub file: the test cases of a `parse_points` helper written
# for Molmo outputs (a Chinese prompt, hence the alt text), found through the code-search index
# (which does not name the repository). The second one is malformed by the model: a stray x1
# without y1 next to a complete x/y pair.
REAL_MULTI = (
    '<points x1="14.0" y1="73.2" x2="16.7" y2="63.6" x3="96.5" y3="59.0" alt="红色盖子的物品">红色 cover</points>'
)
REAL_STRAY_X1 = (
    '<point x="55.4" y="19.0" x1="14.0"  alt="white cover of the switch cover">white cover of the switch cover</point>'
)
# Quoted from a public test of a Molmo point parser (`cognition_layer.tools.vision.molmo.
# description2coordinates`, found through the code-search index): two points in one answer,
# then malformed variants that its author saw and wanted ignored.
REAL_TWO_TAGS = """
    <point x="61.5" y="47.7" alt="Mow">Mow</point>
    <point x="62.5" y="47.7" alt="Miaw">Miaw</point>
    """
REAL_UNQUOTED = "<point x=61.5 y=47.7 alt=''>Mow</point>"
REAL_BROKEN_CLOSE = '<point x="62.5" y="47.7" alt="Miaw"Miaw/point>'
REAL_BROKEN_QUOTE = '<point x="62.5 y="47.7" alt="Miaw">Miaw</point'
# Quoted from a public evaluation note (found through the code-search index) on what Qwen3-VL
# emits when asked to point: Molmo-style tags but in thousandths. Molmo's own reference parser
# (C. Clark, https://huggingface.co/allenai/Molmo-7B-O-0924/discussions/1) treats any value
# above 100 as an invalid output; so do we.
QWEN_THOUSANDTHS = (
    '<points x1="154" y1="104" x2="885" y2="104" alt="parts of the background">parts of the background</points>'
)


def test_single_point_with_alt_text() -> None:
    points = parse_answer(' <point x="61.5" y="40.3" alt="red cube">red cube</point>')
    assert _xy(points) == [(61.5, 40.3)]
    assert points[0].label == "red cube" and points[0].image_index == 0


def test_real_multi_point_answer_keeps_order_and_label() -> None:
    points = parse_answer(REAL_MULTI)
    assert _xy(points) == [(14.0, 73.2), (16.7, 63.6), (96.5, 59.0)]
    assert {p.label for p in points} == {"红色盖子的物品"}


def test_real_stray_indexed_coordinate_is_dropped_not_fatal() -> None:
    points = parse_answer(REAL_STRAY_X1)
    assert _xy(points) == [(55.4, 19.0)]
    assert points[0].label == "white cover of the switch cover"


def test_real_two_tags_in_one_answer() -> None:
    points = parse_answer(REAL_TWO_TAGS)
    assert _xy(points) == [(61.5, 47.7), (62.5, 47.7)]
    assert [p.label for p in points] == ["Mow", "Miaw"]


def test_real_malformed_variants() -> None:
    # Unquoted values are unambiguous: accepted (more tolerant than the quoted test wanted).
    unquoted = parse_answer(REAL_UNQUOTED)
    assert _xy(unquoted) == [(61.5, 47.7)] and unquoted[0].label == "Mow"
    # A broken closing tag does not hide complete coordinates.
    assert _xy(parse_answer(REAL_BROKEN_CLOSE)) == [(62.5, 47.7)]
    # x="62.5 y=" is not a number and y is then missing: no point.
    assert parse_answer(REAL_BROKEN_QUOTE) == []


def test_values_above_100_are_invalid_like_molmos_reference_parser() -> None:
    assert _xy(parse_answer(QWEN_THOUSANDTHS)) == []  # x1=154 and x2=885 > 100
    assert _xy(parse_answer('<points x1="54" y1="10.5" x2="101" y2="3">a</points>')) == [(54.0, 10.5)]


def test_whitespace_quotes_order_and_case_are_tolerated() -> None:
    variants = [
        "<point y='40.3' x='61.5'>red cube</point>",
        '<POINT  x = "61.5"\n y = "40.3" alt = "red cube" >red cube</POINT>',
        'Sure! Here it is: < point alt="red cube" x="61.5" y="40.3"/> Hope that helps.',
        '<point x="61.5" y="40.3" alt="red cube">red cube',  # never closed (cut by max_new_tokens)
        '<points y1="40.3" alt="red cube" x1="61.5">red cube</points>',
    ]
    for answer in variants:
        assert _xy(parse_answer(answer)) == [(61.5, 40.3)], answer


def test_label_falls_back_to_inner_text() -> None:
    assert parse_answer('<point x="1" y="2">the mug</point>')[0].label == "the mug"
    assert parse_answer('<point x="1" y="2">')[0].label == ""


# --------------------------------------------------------------------------- Molmo2 (coords)

# Strings in the exact layout allenai/molmo2's UnifiedPointFormatter writes
# (olmo/preprocessing/point_formatter.py): image index, then "point-index x y" with x, y in
# thousandths printed %03d; images separated by tab (html-v1) or ";" (html-v2); counting mode
# "Counting the <points ...>label</points> shows a total of N."; "There are none." for zero.


def test_molmo2_single_image_thousandths() -> None:
    points = parse_answer('<points alt="red cube" coords="1 1 523 412">red cube</points>')
    assert _xy(points) == [(52.3, 41.2)]
    assert points[0].label == "red cube" and points[0].image_index == 0


def test_molmo2_several_points_and_images() -> None:
    tab = parse_answer('<points coords="1 1 120 340 2 610 300\t2 3 480 512">cups</points>')
    assert _xy(tab) == [(12.0, 34.0), (61.0, 30.0), (48.0, 51.2)]
    assert [p.image_index for p in tab] == [0, 0, 1]
    semicolon = parse_answer('<points coords="1 1 120 340;2 2 048 005">cups</points>')
    assert _xy(semicolon) == [(12.0, 34.0), (4.8, 0.5)]
    assert [p.image_index for p in semicolon] == [0, 1]


def test_molmo2_counting_sentence_and_percent_scale() -> None:
    answer = 'Counting the <points coords="1 1 120 340 2 610 300">cups</points> shows a total of 2.'
    assert _xy(parse_answer(answer)) == [(12.0, 34.0), (61.0, 30.0)]
    assert _xy(parse_answer('<points coords="1 1 52.3 41.2">x</points>')) == [(52.3, 41.2)]  # "100.0" scale
    assert parse_answer('<points coords="1 1 1523 412">x</points>') == []  # beyond 1000


# --------------------------------------------------------------------------- nothing / garbage


@pytest.mark.parametrize(
    "answer",
    [
        "",
        " There are none.",
        "I cannot find a red cube in this image.",
        "<point",
        '<point x="61.5" y="4',  # truncated mid-number and mid-tag
        "<point x='abc' y='1'>",
        '<point x="nan" y="inf">',
        '<point x="-3" y="50">',
        '<pointer x="10" y="10">',
        "</point>",
        '<points coords="">none</points>',
        '<points coords="0 1 100 100">bad image index</points>',
        "\x00\xff<<<>>>\"'=",
        "<point x=" + "9" * 400 + ' y="1">',
        '<points coords="' + "9" * 400 + ' 1 500 500">an image index too long for a float</points>',
    ],
)
def test_no_point_is_an_empty_list_not_a_crash(answer: str) -> None:
    assert parse_answer(answer) == []


# --------------------------------------------------------------------------- pixels and prompts


def test_fractions_map_to_opencv_pixel_centres_and_back() -> None:
    assert fraction_to_pixel(0.5, 128) == pytest.approx(63.5)  # the image centre
    assert fraction_to_pixel(0.0, 128) == 0.0  # the left edge clamps to column 0's centre
    assert fraction_to_pixel(1.0, 128) == 127.0
    for u in (0.0, 10.25, 63.5, 127.0):
        assert fraction_to_pixel(pixel_to_percent(u, 128) / 100.0, 128) == pytest.approx(u)
    point = AnswerPoint(0.25, 0.75)
    assert point.to_pixel(200, 100) == pytest.approx((49.5, 74.5))


def test_format_point_answer_round_trips() -> None:
    text = format_point_answer(61.54, 40.26, 'a "quoted" <label>')
    points = parse_answer(text)
    assert _xy(points) == [(61.5, 40.3)]
    assert "<label>" not in points[0].label


def test_prompts() -> None:
    assert object_phrase("Point to the red cube.") == "red cube"
    assert object_phrase("point at a green block") == "green block"
    assert object_phrase("  the cabinet handle ") == "cabinet handle"
    assert molmo_prompt("red cube") == "point to the red cube"
    assert molmo_prompt("the red cube") == "point to the red cube"
    assert molmo_prompt("Point to the red cube") == "Point to the red cube"
