"""Which instruction words an agent grounds: attention and success by word class.

An agent without images (geometry or orientation features) can only ground words whose
meaning the navigation graph carries -- turns, stairs, "until the end", distances -- and
not objects, rooms or colours. This module measures that from decoded outputs:

* **attention lift** per word class: the share of textual attention the agent gives a
  class's tokens, divided by the class's share of tokens (1 = no preference);
* **success by content**: SR of instructions with and without words of a class, and by
  how many visual-landmark words (objects, rooms, colours) an instruction has, for each
  model side by side -- where a model with geometry beats the vision-blind one tells
  what the geometry grounds.

    python -m selfmon_ros.agent.words --connectivity R2R/connectivity --episodes R2R/R2R_val_seen.json \\
        --result geometry=runs/outputs/selfmon_greedy_val_seen --result vision-blind=runs/outputs/... \\
        --out reports/r2r_real/words.md

A result directory is what :func:`selfmon_ros.agent.inference.write_outputs` writes
(``<mode>_final.json`` and ``<mode>_records.jsonl``). The word lists are ours, written for
R2R's vocabulary; a word belongs to at most one class.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from graph_sim import formats, metrics
from graph_sim.command import run_command
from graph_sim.tokens import tokenize
from graph_sim.world import World
from selfmon_ros.agent.vocab import DEFAULT_MAX_WORDS, EOS

WORD_CLASSES: dict[str, frozenset[str]] = {
    "turn / direction": frozenset(
        """left right straight forward forwards ahead around turn turning veer
        back backwards behind opposite across""".split()
    ),
    "vertical (stairs)": frozenset(
        """stairs stair staircase steps step upstairs downstairs up down climb
        ascend descend top bottom flight landing level floor""".split()
    ),
    "stop / extent": frozenset(
        """stop wait until end reach reached halfway first second third last next
        past before after between beside near towards toward""".split()
    ),
    "room": frozenset(
        """room kitchen bedroom bathroom hallway hall living dining office closet laundry
        porch patio balcony garage foyer entryway entrance lobby corridor den lounge library gym
        studio nursery pantry basement attic deck yard garden pool spa toilet""".split()
    ),
    "object": frozenset(
        """table chair chairs couch sofa bed door doors doorway painting picture pictures
        rug plant plants piano fireplace sink counter window windows mirror lamp tv television desk
        shelf shelves bench railing rail fridge refrigerator shower tub bathtub cabinet cabinets stool
        stools vase statue column columns pillar pillars arch archway wall island armchair
        dresser nightstand ottoman curtains clock sculpture fountain bar oven stove towel""".split()
    ),
    "colour / material": frozenset(
        """white black brown red blue green yellow grey gray orange pink purple
        wooden wood marble tile tiled carpet carpeted stone brick metal gold silver dark light""".split()
    ),
}
LANDMARK_CLASSES = ("room", "object", "colour / material")  # what only pixels show


def word_class(token: str) -> str | None:
    return next((name for name, words in WORD_CLASSES.items() if token in words), None)


def attended_tokens(text: str, max_words: int = DEFAULT_MAX_WORDS) -> list[str]:
    """The tokens textual attention runs over (the encoder's, ``<eos>`` last)."""
    return tokenize(text)[: max_words - 1] + [EOS]


def attention_lift(
    records: Sequence[Mapping], texts: Mapping[str, str], max_words: int = DEFAULT_MAX_WORDS
) -> dict[str, dict[str, float]]:
    """Per class: token share, attention share and their ratio, over every decision record.

    Records whose attention does not run over the instruction's tokens (a language-blind
    agent attends over a lone ``<eos>``) are left out; with none left, the shares are NaN.
    """
    attention = dict.fromkeys(WORD_CLASSES, 0.0)
    tokens = dict.fromkeys(WORD_CLASSES, 0.0)
    total_attention = total_tokens = 0.0
    for record in records:
        words = attended_tokens(texts[record["instr_id"]], max_words)
        weights = np.asarray(record["text_attention"], dtype=np.float64)
        if len(weights) != len(words):
            continue
        for word, weight in zip(words, weights, strict=False):
            cls = word_class(word)
            total_attention += weight
            total_tokens += 1.0
            if cls is not None:
                attention[cls] += weight
                tokens[cls] += 1.0
    if not total_tokens:
        return {cls: dict.fromkeys(("token_share", "attention_share", "lift"), float("nan")) for cls in WORD_CLASSES}
    out = {}
    for cls in WORD_CLASSES:
        token_share = tokens[cls] / total_tokens
        attention_share = attention[cls] / max(total_attention, 1e-12)
        out[cls] = {
            "token_share": token_share,
            "attention_share": attention_share,
            "lift": attention_share / token_share if token_share else float("nan"),
        }
    return out


def landmark_count(text: str) -> int:
    return sum(word_class(t) in LANDMARK_CLASSES for t in tokenize(text))


def success_by_content(success: Mapping[str, bool], texts: Mapping[str, str]) -> dict[str, dict[str, float]]:
    """SR of instructions with / without each class, and by landmark-word tercile."""
    ids = sorted(success)
    tokens = {i: tokenize(texts[i]) for i in ids}
    table: dict[str, dict[str, float]] = {}
    for cls, words in WORD_CLASSES.items():
        has = [i for i in ids if not words.isdisjoint(tokens[i])]
        lacks = [i for i in ids if words.isdisjoint(tokens[i])]
        table[f"with {cls}"] = {"instructions": len(has), "sr": _rate(success, has)}
        table[f"without {cls}"] = {"instructions": len(lacks), "sr": _rate(success, lacks)}
    counts = np.array([landmark_count(texts[i]) for i in ids])
    edges = np.quantile(counts, [1 / 3, 2 / 3]) if len(ids) else np.zeros(2)
    buckets = (
        ("few landmark words", counts <= edges[0]),
        ("some landmark words", (counts > edges[0]) & (counts <= edges[1])),
        ("many landmark words", counts > edges[1]),
    )
    for name, mask in buckets:
        chosen = [i for i, keep in zip(ids, mask, strict=False) if keep]
        low, high = (int(counts[mask].min()), int(counts[mask].max())) if chosen else (0, 0)
        table[f"{name} ({low}-{high})"] = {"instructions": len(chosen), "sr": _rate(success, chosen)}
    return table


def _rate(success: Mapping[str, bool], ids: Sequence[str]) -> float:
    return float(np.mean([success[i] for i in ids])) if ids else float("nan")


def load_result(directory: Path, mode: str, world: World, episodes: Mapping[str, formats.InstructionEpisode]):
    """(per-instruction success, decision records) of one written inference result."""
    final = formats.load_submission(directory / f"{mode}_final.json")
    per = metrics.score_walks(final, [episodes[k] for k in final], world)
    records_path = directory / f"{mode}_records.jsonl"
    records = [json.loads(line) for line in records_path.read_text().splitlines() if line.strip()]
    return {k: bool(m.success) for k, m in per.items()}, records


def format_report(lifts: Mapping[str, Mapping], content: Mapping[str, Mapping]) -> str:
    names = list(lifts)
    lines = [
        "Attention lift (attention share / token share; 1 = no preference):",
        "",
        "| word class | token share | " + " | ".join(f"{n} attention | {n} lift" for n in names) + " |",
        "|---|---:|" + "---:|---:|" * len(names),
    ]
    for cls in WORD_CLASSES:
        share = next(
            (lifts[n][cls]["token_share"] for n in names if not math.isnan(lifts[n][cls]["token_share"])), float("nan")
        )
        cells = [f"{lifts[n][cls]['attention_share']:.3f} | {lifts[n][cls]['lift']:.2f}" for n in names]
        lines.append(f"| {cls} | {share:.3f} | " + " | ".join(cells) + " |")
    lines += [
        "",
        "Success rate by what the instruction mentions:",
        "",
        "| instructions | count | " + " | ".join(f"{n} SR" for n in names) + " |",
        "|---|---:|" + "---:|" * len(names),
    ]
    for key in next(iter(content.values())):
        count = next(iter(content.values()))[key]["instructions"]
        lines.append(f"| {key} | {count} | " + " | ".join(f"{content[n][key]['sr']:.3f}" for n in names) + " |")
    return "\n".join(lines) + "\n"


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--connectivity", type=Path, required=True)
    parser.add_argument("--episodes", type=Path, nargs="+", required=True, help="the split the results decode")
    result_help = "a written inference result (repeatable; columns in this order)"
    parser.add_argument("--result", action="append", required=True, metavar="NAME=DIR", help=result_help)
    parser.add_argument("--mode", default="greedy", help="which mode's files in each directory (default greedy)")
    parser.add_argument("--max-words", type=int, default=DEFAULT_MAX_WORDS)
    parser.add_argument("--out", type=Path, default=None, help="write the markdown tables here too")
    args = parser.parse_args(argv)
    return run_command("selfmon_ros.agent.words", lambda: _report(args))


def _report(args: argparse.Namespace) -> int:
    episodes = {e.instr_id: e for e in formats.expand_instructions(formats.load_episodes_many(args.episodes))}
    world = World.from_connectivity_dir(args.connectivity, sorted({e.scan for e in episodes.values()}))
    texts = {k: e.instruction for k, e in episodes.items()}
    lifts, content = {}, {}
    for item in args.result:
        name, sep, directory = item.partition("=")
        if not sep:
            raise ValueError(f"--result {item!r}: expected NAME=DIR")
        success, records = load_result(Path(directory), args.mode, world, episodes)
        lifts[name] = attention_lift(records, texts, args.max_words)
        content[name] = success_by_content(success, texts)
    report = format_report(lifts, content)
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(report)
        print(f"selfmon_ros.agent.words: wrote {args.out}", file=sys.stderr)
    print(report)
    return 0


if __name__ == "__main__":
    sys.exit(main())
