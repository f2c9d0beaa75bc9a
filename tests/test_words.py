"""Word-class analysis of decoded outputs: attention lift and success by content."""

from __future__ import annotations

import math

import pytest

from fixtures import CORRIDOR, episode, make_world, write_dataset
from graph_sim import formats
from selfmon_ros.agent import words


def test_every_word_has_at_most_one_class() -> None:
    seen: dict[str, str] = {}
    for name, members in words.WORD_CLASSES.items():
        for word in members:
            assert word not in seen, f"{word!r} is in {seen.get(word)!r} and {name!r}"
            seen[word] = name
    assert words.word_class("stairs") == "vertical (stairs)" and words.word_class("sofa") == "object"
    assert words.word_class("the") is None


def test_attention_lift_is_attention_share_over_token_share() -> None:
    texts = {"a": "Turn left at the sofa."}  # turn left at the sofa . <eos>: 7 tokens
    # All attention on "sofa" (index 4): object share of tokens 1/7, of attention 1.
    records = [{"instr_id": "a", "text_attention": [0, 0, 0, 0, 1.0, 0, 0]}]
    lift = words.attention_lift(records, texts)
    assert lift["object"]["token_share"] == pytest.approx(1 / 7)
    assert lift["object"]["attention_share"] == pytest.approx(1.0)
    assert lift["object"]["lift"] == pytest.approx(7.0)
    assert lift["turn / direction"]["token_share"] == pytest.approx(2 / 7)  # turn, left
    assert lift["turn / direction"]["lift"] == pytest.approx(0.0)
    assert math.isnan(lift["room"]["lift"])  # no room word at all


def test_attention_runs_over_the_truncated_tokens() -> None:
    texts = {"a": " ".join(["left"] * 100)}
    records = [{"instr_id": "a", "text_attention": [1 / 80] * 80}]
    lift = words.attention_lift(records, texts, max_words=80)
    assert lift["turn / direction"]["token_share"] == pytest.approx(79 / 80)  # 79 words + <eos>


def test_attention_over_other_tokens_is_left_out() -> None:
    texts = {"a": "Turn left at the sofa."}
    blind = [{"instr_id": "a", "text_attention": [1.0]}]  # a language-blind agent: one <eos>
    lift = words.attention_lift(blind, texts)
    assert all(math.isnan(v["lift"]) and math.isnan(v["token_share"]) for v in lift.values())
    mixed = blind + [{"instr_id": "a", "text_attention": [0, 0, 0, 0, 1.0, 0, 0]}]
    assert words.attention_lift(mixed, texts)["object"]["lift"] == pytest.approx(7.0)


def test_success_by_content_splits_instructions() -> None:
    texts = {
        "1": "Go up the stairs and stop.",
        "2": "Walk past the red sofa into the kitchen.",
        "3": "Turn left and wait.",
        "4": "Go down the stairs by the table.",
    }
    success = {"1": True, "2": False, "3": True, "4": False}
    table = words.success_by_content(success, texts)
    assert table["with vertical (stairs)"] == {"instructions": 2, "sr": 0.5}
    assert table["without vertical (stairs)"] == {"instructions": 2, "sr": 0.5}
    assert table["with object"] == {"instructions": 2, "sr": 0.0}
    assert table["without object"] == {"instructions": 2, "sr": 1.0}
    buckets = {k: v for k, v in table.items() if "landmark words" in k}
    assert sum(v["instructions"] for v in buckets.values()) == 4
    assert words.landmark_count(texts["2"]) == 3  # red, sofa, kitchen


def test_cli_reads_written_results(tmp_path, capsys) -> None:
    scan = make_world([CORRIDOR])[CORRIDOR]
    path = scan.shortest_path(scan.viewpoints[0], scan.viewpoints[-1])
    text = "Turn left at the sofa and stop."
    root = write_dataset(tmp_path / "data", {"walks": [episode(7, CORRIDOR, path, instructions=(text,))]})
    result = tmp_path / "result"
    result.mkdir()
    formats.write_submission(result / "greedy_final.json", {"7_0": [(v, 0.0, 0.0) for v in path]})
    tokens = words.attended_tokens(text)
    (result / "greedy_records.jsonl").write_text(
        '{"instr_id": "7_0", "text_attention": %s}\n' % ([1 / len(tokens)] * len(tokens))
    )
    out = tmp_path / "words.md"
    code = words.main(
        [
            "--connectivity",
            str(root / "connectivity"),
            "--episodes",
            str(root / "R2R_walks.json"),
            "--result",
            f"agent={result}",
            "--out",
            str(out),
        ]
    )
    assert code == 0
    text = out.read_text()
    assert "| turn / direction |" in text and "agent SR" in text
    assert (
        words.main(
            [
                "--connectivity",
                str(root / "connectivity"),
                "--episodes",
                str(root / "R2R_walks.json"),
                "--result",
                str(result),
            ]
        )
        == 2
    )
    assert "expected NAME=DIR" in capsys.readouterr().err
