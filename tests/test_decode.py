"""Feasible decoding of event sequences, checked against hand-computed alignments."""

from __future__ import annotations

import math

import pytest

from pipeline.model.tasks import build_task_graph, is_feasible
from pipeline.segment.decode import DecodeParams, decode

P = DecodeParams()


def events(*items):
    """Each item: action, or (action, conf), or [(action, conf), ...] alternatives."""
    out = []
    for item in items:
        if isinstance(item, int):
            out.append([(item, 0.9)])
        elif isinstance(item, tuple):
            out.append([item])
        else:
            out.append(list(item))
    return out


def keep(c: float) -> float:
    return -math.log(c)


def test_feasible_sequence_is_unchanged(study):
    graph = build_task_graph(study.canonical)
    result = decode(graph, events(0, 1, 2, 3, 4, 5))
    assert result.sequence == (0, 1, 2, 3, 4, 5)
    assert result.unchanged and not result.dropped
    assert [s.event for s in result.steps] == [0, 1, 2, 3, 4, 5]
    assert result.cost == pytest.approx(6 * keep(0.9))


def test_missed_event_is_inserted_in_the_longest_gap(study):
    graph = build_task_graph(study.canonical)
    # "screw short bolt" left no event; 6 s passed between "screw long bolt" and "insert long wire"
    gaps = [2.0, 1.0, 1.0, 1.0, 6.0, 1.0]
    result = decode(graph, events(0, 1, 2, 3, 5), P, gaps_s=gaps)
    assert result.sequence == (0, 1, 2, 3, 4, 5)
    inferred = [k for k, s in enumerate(result.steps) if s.event is None]
    assert inferred == [4]
    assert result.steps[4].confidence == pytest.approx(math.exp(-P.insert_cost))
    assert result.cost == pytest.approx(5 * keep(0.9) + P.insert_cost - P.gap_bonus)


def test_spurious_event_is_dropped(study):
    graph = build_task_graph(study.canonical)
    # "screw long bolt" seen twice; the weak second sighting is the spurious one
    result = decode(graph, events(0, (3, 0.95), 1, 2, (3, 0.4), 4, 5))
    assert result.sequence == (0, 3, 1, 2, 4, 5)
    assert result.dropped == (4,)
    assert result.cost == pytest.approx(5 * keep(0.9) + keep(0.95) - math.log(1 - 0.4))


def test_precondition_violation_drops_and_reinserts(study):
    graph = build_task_graph(study.canonical)
    # a weak "screw long bolt" before its bolt is in: keeping it is infeasible
    result = decode(graph, events((3, 0.3), 0, 1, 2, 4, 5), P, gaps_s=[5.0, 1, 1, 1, 1, 1, 1])
    assert is_feasible(study.canonical, result.sequence)
    assert result.dropped == (0,)
    assert [s.event for s in result.steps].count(None) == 1
    assert result.cost == pytest.approx(-math.log(0.7) + 5 * keep(0.9) + P.insert_cost
                                        - P.gap_bonus * 1 / 5)


def test_ambiguous_bolt_resolved_by_feasibility(study):
    """Actual task: a dwell between a main-wing bolt (action 4) and the tail-wing bolt (5)
    before the tail-wing bolt is in: only 'main wing' is feasible, although 5 scored higher."""
    task = study.actual
    graph = build_task_graph(task)
    seq = [0, 1, 2, 2, 2, 2, "amb", 4, 4, 4, 3, 5, 6, 6, 6, 6, 7]
    items = [[(5, 0.55), (4, 0.45)] if a == "amb" else a for a in seq]
    result = decode(graph, events(*items))
    assert result.sequence == (0, 1, 2, 2, 2, 2, 4, 4, 4, 4, 3, 5, 6, 6, 6, 6, 7)
    assert result.steps[6].changed and result.steps[6].confidence == pytest.approx(0.45)
    assert sum(s.changed for s in result.steps) == 1 and not result.dropped
    assert result.cost == pytest.approx(16 * keep(0.9) + keep(0.45))


def test_ambiguous_bolt_keeps_the_better_reading_when_both_fit(study):
    graph = build_task_graph(study.actual)
    seq = [0, 1, 2, 3, 2, 2, 2, "amb", 4, 4, 4, 5, 6, 6, 6, 6, 7]
    items = [[(4, 0.6), (5, 0.3)] if a == "amb" else a for a in seq]
    result = decode(graph, events(*items))
    # 5 also fits here, but then the later "5" would have to become a 4: costlier
    assert result.sequence[7] == 4 and not result.steps[7].changed


def test_no_events_infers_a_complete_sequence(study):
    graph = build_task_graph(study.canonical)
    result = decode(graph, [])
    assert is_feasible(study.canonical, result.sequence)
    assert all(s.event is None for s in result.steps)
    assert result.cost == pytest.approx(6 * P.insert_cost)


def test_certain_events_can_still_be_dropped(study):
    graph = build_task_graph(study.canonical)
    result = decode(graph, events(0, 1, 2, 3, 4, 5, (5, 1.0)))
    assert is_feasible(study.canonical, result.sequence) and len(result.dropped) == 1


def test_decoding_is_deterministic(study):
    graph = build_task_graph(study.actual)
    items = events(0, 2, 1, 2, 4, 2, 3, 6, 5, 6, 7, 4)
    first = decode(graph, items)
    assert all(decode(graph, items) == first for _ in range(3))
    assert is_feasible(study.actual, first.sequence)
