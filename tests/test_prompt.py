"""companion.io.prompt: validation, thread safety, bounded inbox, --prompt parsing."""

from __future__ import annotations

import math
import threading

import pytest

from companion.io.prompt import BoxPrompt, PointPrompt, PromptInbox, Release, parse_prompt_arg


def test_valid_prompts_pass_through_in_order():
    box = PromptInbox((960, 544))
    box.put(PointPrompt(10, 20))
    box.put(BoxPrompt((1, 2, 30, 40)))
    box.put(Release())
    got = box.take()
    assert got == [PointPrompt(10.0, 20.0), BoxPrompt((1.0, 2.0, 30.0, 40.0)), Release()]
    assert box.take() == [] and box.accepted == 3


@pytest.mark.parametrize("p,words", [
    (PointPrompt(math.nan, 3), "finite"), (PointPrompt(3, math.inf), "finite"),
    (PointPrompt(-1, 3), "outside"), (PointPrompt(960, 3), "outside"), (PointPrompt(3, 544), "outside"),
    (PointPrompt("a", 3), "number"),
    (BoxPrompt((0, 0, 0, 5)), "width and height"), (BoxPrompt((900, 0, 100, 5)), "not inside"),
    (BoxPrompt((0, 0, 5)), "(x, y, w, h)"), (BoxPrompt((0, math.nan, 5, 5)), "finite"),
    ("click", "not a prompt"),
])
def test_invalid_prompts_rejected_with_reason(p, words):
    box = PromptInbox((960, 544))
    with pytest.raises(ValueError, match=None) as e:
        box.put(p)
    assert words in str(e.value)
    assert box.take() == [] and box.rejected == 1


def test_bounded_newest_win():
    box = PromptInbox((100, 100), max_items=4)
    for i in range(10):
        box.put(PointPrompt(i, i))
    assert [p.x_px for p in box.take()] == [6.0, 7.0, 8.0, 9.0]


def test_frame_size_can_be_set_later():
    box = PromptInbox(None)
    box.put(PointPrompt(5000, 5000))  # no size known: only finiteness checked
    box.set_frame_size(640, 480)
    with pytest.raises(ValueError):
        box.put(PointPrompt(5000, 5000))
    assert box.frame_size_wh_px == (640, 480)


def test_thread_safe_put_take():
    box = PromptInbox((1000, 1000), max_items=100000)
    got = []

    def producer(k):
        for i in range(500):
            box.put(PointPrompt(k, i))

    threads = [threading.Thread(target=producer, args=(k,)) for k in range(4)]
    for t in threads:
        t.start()
    while any(t.is_alive() for t in threads):
        got += box.take()
    got += box.take()
    assert len(got) == 2000 and box.accepted == 2000


def test_parse_prompt_arg():
    assert parse_prompt_arg("480,272") == PointPrompt(480.0, 272.0)
    assert parse_prompt_arg(" 1.5 , 2 ") == PointPrompt(1.5, 2.0)
    assert parse_prompt_arg("1,2,30,40") == BoxPrompt((1.0, 2.0, 30.0, 40.0))
    for bad in ("", "1", "1,2,3", "a,b", "1,,2", "nan,1", "1,2,0,5"):
        with pytest.raises(ValueError):
            parse_prompt_arg(bad)
