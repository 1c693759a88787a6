"""The events timeline without a browser: one clock, slip storms collapsed, the last event reached, the fault's site."""

from __future__ import annotations

import numpy as np

from ttviz.app import scene, timeline
from ttviz.engine.explain import Event, fault_site


def test_repeated_slips_are_one_line_with_their_span_and_count() -> None:
    events = [Event("left", 1.0, "grasp")]
    events += [Event("left", 1.5 + 0.1 * i, "slip") for i in range(35)]
    events += [Event("right", 5.0, "slip"), Event("left", 6.0, "release"), Event("left", 6.5, "slip")]
    lines = timeline.timeline(events)
    assert [(ln.kind, ln.gripper, ln.count) for ln in lines] == [
        ("grasp", "left", 1),
        ("slip", "left, right", 36),  # both grippers' slips of one storm
        ("release", "left", 1),
        ("slip", "left", 1),
    ]
    assert lines[1].label(2) == "2. 1.50–5.00 s · slip ×36 · left, right"
    assert lines[0].label(1) == "1. 1.00 s · grasp · left"  # the simulator's clock, as the step text shows it
    assert (lines[1].first, lines[1].last) == (1, 36)


def test_the_current_line_follows_the_frame_and_reaches_the_last_event() -> None:
    times = np.arange(10) * 0.5 + 0.25  # the recording starts after the clock's origin
    events = [Event("left", 1.0, "grasp"), Event("left", 1.0, "release"), Event("left", 3.3, "grasp")]
    events.append(Event("rope", 9.0, "fault"))  # after the last recorded frame
    lines = timeline.timeline(events)
    frames = timeline.line_frames(lines, times)
    assert list(frames) == [scene.frame_of_event(times, e.time) for e in events]
    current = [timeline.current_line(frames, f, len(times)) for f in range(len(times))]
    assert current[0] == -1 and current[2] == 1 and current[7] == 2
    assert current[-1] == len(lines) - 1  # every event has happened at the last frame
    assert timeline.current_line(np.zeros(0, dtype=np.int64), 9, len(times)) == -1


def test_the_fault_site_is_the_overstretched_edge_or_the_vertex_off_the_table() -> None:
    nodes = np.zeros((4, 6, 3))
    nodes[..., 0] = np.arange(6) * 0.02
    fell = nodes.copy()
    nodes[2, 4:, 0] += 0.05  # frame 2: edge 3-4 stretched
    fell[3, 1, 2] = -0.2  # frame 3: vertex 1 below the table
    times = np.array([0.1, 0.2, 0.3, 0.4])
    site = fault_site("overstretch", times, nodes)
    assert (site.frame, site.vertices, site.time) == (2, (3, 4), 0.3)
    np.testing.assert_allclose(site.position, nodes[2, 3:5].mean(0))
    site = fault_site("off_table", times, fell)
    assert (site.frame, site.vertices) == (3, (1,))
    np.testing.assert_allclose(site.position, fell[3, 1])
    site = fault_site("unstable", times, nodes)
    assert site.frame == 3 and site.vertices == ()
