"""The model card of an adapted weights file: what it was adapted from, on what, how, and the label-free figures."""

from __future__ import annotations


def _pct(v: float) -> str:
    return f"{100 * v:.1f} %"


def headline(record: dict) -> str:
    """One line: the label-free check's before and after, and what the file holds."""
    b, a = record["before"], record["after"]
    held = f"{record['heldout']} held-out scans, {a['pairs']} reference pairs"
    figures = (f"inlier ratio {_pct(b['inlier_ratio'])} -> {_pct(a['inlier_ratio'])}, match recall {_pct(b['match_recall'])} -> "
               f"{_pct(a['match_recall'])}, confirmed registrations {b['confirmed']} -> {a['confirmed']}")
    verdict = ("the adapted network" if record["improved"] else
               "the adapted network, kept though the check found no improvement" if record["adapted"] else
               "the starting network unchanged: the check found no improvement")
    return f"label-free check on {held}: {figures}; this file holds {verdict}"


def adapted_card(start_meta: dict, record: dict) -> str:
    """The card's Markdown, front matter first (the fields of :data:`~graphite_features.weights.CARD_FIELDS`).

    Args:
        start_meta: the starting weights file's metadata (its card fields under ``"model"``).
        record: what :func:`~graphite_features.adapt.adapt` did (scans, steps, signals, figures, seconds, command).
    """
    start = start_meta.get("model", {})
    base = start.get("name", "unnamed weights")
    version = start.get("version", "")
    trained = record["scans"] - record["heldout"]
    signals = ", ".join(record["signals"])
    command = record.get("command") or "graphite_features.adapt.adapt(...)"
    kind = "adapted" if record["adapted"] else "not adapted"
    fields = {
        "name": f"{base}-adapted",
        "version": f"{version}+adapted" if version else "adapted",
        "summary": f"{base} {kind} to {record['scans']} unlabelled scans of the user's ({signals}); "
                   + ("the adapted network" if record["adapted"] else "the starting network unchanged"),
        "use_for": start.get("use_for", "what the starting model is for") + "; best on scans like those it was adapted to",
        "inputs": start.get("inputs", "as the starting model"),
        "trained_on": f"{start.get('trained_on', 'the starting model')}; then adapted without labels to {trained} of "
                      f"{record['scans']} scans ({record['heldout']} held out)",
        "recipe": command,
        "headline": headline(record),
    }
    front = "\n".join(f"{k}: {' '.join(str(v).split())}" for k, v in fields.items())
    b, a = record["before"], record["after"]
    seconds = record["seconds"]
    minutes = seconds.get("total", 0.0) / 60.0
    body = f"""# {fields['name']} {fields['version']}

`{base}` {version} adapted by `graphite adapt` to {record['scans']} of the user's own scans, without
labels: no pose, no correspondence and no ground truth was read. {record['heldout']} scans were held
out of training for the check below. This file holds
{"the adapted network" if record["adapted"] else "**the starting network, unchanged**"}, with the
starting model's settings (patch radius, members, sensor rule).

## How

- Signals: {signals} ({record['steps']} optimiser steps; training pairs in the last round:
  {', '.join(f'{k} {v}' for k, v in record['training_pairs'].items()) or 'none'}).
- Registrations confirmed by triangles, per pass: {', '.join(f'{k} {v}' for k, v in record['confirmed'].items())}.
- Voxel {record['voxel_size']:g} (the scans' units), seed {record['seed']}, {minutes:.1f} minutes of wall time.
- Command: `{command}`

## Label-free check

Held-out pairs that either model confirms, with that model's pose as the reference; a mutual match
is an inlier within 4 voxels of its match under it, a pair is matched when 5 % of its matches are.

| | starting model | adapted |
| --- | --- | --- |
| held-out registrations confirmed | {b['confirmed']} | {a['confirmed']} |
| reference pairs | {b['pairs']} | {a['pairs']} |
| inlier ratio | {_pct(b['inlier_ratio'])} | {_pct(a['inlier_ratio'])} |
| match recall | {_pct(b['match_recall'])} | {_pct(a['match_recall'])} |

The rule: the adapted network is written when its inlier ratio is higher and its match recall is not
lower; otherwise the starting one (unless `--keep-adapted`). Verdict: {"improved" if record["improved"] else "not improved"}.

## Starting model

{_starting_card(start_meta, base)}
"""
    return f"---\n{front}\n---\n{body}"


def _starting_card(start_meta: dict, base: str) -> str:
    """The starting model's card without its front matter, its headings one level down."""
    text = start_meta.get("card")
    if not text:
        return f"(the starting model {base} carries no card)"
    body = text.split("\n---", 1)[-1].strip() if text.startswith("---") else text.strip()
    return "\n".join("#" + line if line.startswith("#") else line for line in body.splitlines())
