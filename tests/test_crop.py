"""CROP rules: generation with clipping, the similarity rule (the paper's example), refinement, reset, archive."""

import numpy as np
import pytest

from crop_verify.crop import CropArchive, CropBuffer, CropCollector, CropRule
from crop_verify.properties import property_set_from_dict

N = 23
LOW = (0.0,) * 22 + (-1.0,)
HIGH = (1.0,) * 23


def rule(**kw) -> CropRule:
    return CropRule(LOW, HIGH, **kw)


def state(**values) -> np.ndarray:
    x = np.full(N, 0.5)
    for key, v in values.items():
        x[int(key[1:])] = v
    return x


def test_generate_is_eps_below_the_state_and_clipped_to_bounds():
    x = state(x0=0.004, x5=0.3, x22=-0.995)
    lower, upper = rule(eps=0.01).generate(x)
    np.testing.assert_allclose(upper, x)
    assert lower[0] == 0.0 and upper[0] == pytest.approx(0.004)  # clipped at the lidar's lower bound
    assert lower[5] == pytest.approx(0.29)
    assert lower[22] == -1.0  # clipped at the heading's lower bound


def test_generate_clips_a_state_outside_the_bounds():
    lower, upper = rule().generate(state(x3=1.2))
    assert upper[3] == 1.0 and lower[3] == 1.0


def test_paper_example_two_lidar_intervals_gap_086_are_not_similar():
    r = rule(beta=0.1)
    lo_a, hi_a = np.full(N, 0.5), np.full(N, 0.51)
    lo_a[0], hi_a[0] = 0.03, 0.04  # inside psi = [0, 0.09]
    lo_b, hi_b = lo_a.copy(), hi_a.copy()
    lo_b[0], hi_b[0] = 0.90, 0.95  # gap 0.90 - 0.04 = 0.86 > beta
    assert r.not_similar(lo_a, hi_a, lo_b[None], hi_b[None]).tolist() == [True]
    assert r.not_similar(lo_b, hi_b, lo_a[None], hi_a[None]).tolist() == [True]  # symmetric
    assert rule(beta=0.9).not_similar(lo_a, hi_a, lo_b[None], hi_b[None]).tolist() == [False]


def test_overlapping_intervals_are_similar_even_inside_psi():
    r = rule()
    lo_a, hi_a = np.full(N, 0.5), np.full(N, 0.51)
    lo_a[0], hi_a[0] = 0.02, 0.05
    lo_b, hi_b = lo_a.copy(), hi_a.copy()
    lo_b[0], hi_b[0] = 0.04, 0.3
    assert r.not_similar(lo_a, hi_a, lo_b[None], hi_b[None]).tolist() == [False]


def test_a_large_gap_outside_psi_or_outside_the_psi_inputs_is_similar():
    r = rule()
    lo_a, hi_a = np.full(N, 0.5), np.full(N, 0.51)
    lo_b, hi_b = lo_a.copy(), hi_a.copy()
    lo_b[4], hi_b[4] = 0.95, 1.0  # gap 0.44 but neither interval inside psi
    lo_a[21], hi_a[21] = 0.0, 0.05
    lo_b[21], hi_b[21] = 0.9, 1.0  # goal distance: not a psi input
    assert r.not_similar(lo_a, hi_a, lo_b[None], hi_b[None]).tolist() == [False]


def test_buffer_merges_similar_properties_and_adds_different_ones():
    buf = CropBuffer(rule())
    assert buf.add(state(x10=0.05), 0, {"step": 1}) == 0
    assert buf.add(state(x10=0.06, x3=0.2), 0, {"step": 2}) == 0  # similar: merged
    assert len(buf) == 1
    np.testing.assert_allclose(buf.lower[0][[3, 10]], [0.19, 0.04])
    np.testing.assert_allclose(buf.upper[0][[3, 10]], [0.5, 0.06])
    assert buf.provenance[0]["merges"] == 1 and buf.provenance[0]["step"] == 1
    assert buf.add(state(x10=0.05), 2, {"step": 3}) == 1  # another action: never compared
    assert buf.add(state(x10=0.7, x0=0.02), 0, {"step": 4}) == 2  # front ray 0.04..0.06 vs 0.69..0.7: not similar
    assert buf.action == [0, 2, 0]


def test_contains_match_compares_only_with_boxes_that_hold_the_state():
    by_action, as_written = CropBuffer(rule()), CropBuffer(rule(match="contains"))
    for buf in (by_action, as_written):
        buf.add(state(x10=0.05), 0, {})
        buf.add(state(x10=0.06, x3=0.2), 0, {})  # similar to the first, but outside its box
    assert len(by_action) == 1 and len(as_written) == 2
    as_written.add(state(x10=0.055, x3=0.2), 0, {})  # inside the second box (x10 in 0.05..0.06, x3 in 0.19..0.2)
    assert len(as_written) == 2 and as_written.provenance[1]["merges"] == 1
    np.testing.assert_allclose(as_written.lower[1][[3, 10]], [0.19, 0.045])  # extended by eps below the state only
    with pytest.raises(ValueError, match="match must be one of"):
        rule(match="nearest")


def test_the_first_property_is_added_to_an_empty_buffer():
    buf = CropBuffer(rule())
    buf.add(state(), 1, {})
    assert len(buf) == 1  # the paper's Algorithm 1, read literally, would never add it


def test_merge_uses_the_first_similar_property_and_stamps_every_version():
    buf = CropBuffer(rule())
    buf.add(state(x10=0.05), 0, {})
    buf.add(state(x10=0.05, x0=0.9), 0, {})  # x0: 0.89..0.9 vs 0.49..0.5 not in psi -> similar, merged
    stamps = list(buf.stamp)
    buf.add(state(x10=0.04), 0, {})
    assert len(buf) == 1 and buf.stamp[0] != stamps[0] and buf.provenance[0]["merges"] == 2
    stamps = list(buf.stamp)
    buf.add(state(x10=0.045, x0=0.7), 0, {})  # inside the box already: merged, box unchanged, same stamp
    assert buf.stamp == stamps and buf.provenance[0]["merges"] == 3


def test_collector_resets_buffers_per_episode_and_archives_with_provenance():
    col = CropCollector(rule(), num_envs=2)
    col.observe(0, state(x10=0.05), 0, {"episode": 0, "step": 7})
    col.observe(1, state(x10=0.05), 3, {"episode": 1, "step": 2})
    col.observe(0, state(x10=0.06), 0, {"episode": 0, "step": 8})
    col.end_episode(0)
    assert len(col.buffers[0]) == 0 and len(col.buffers[1]) == 1 and len(col.archive) == 1
    col.observe(0, state(x10=0.05), 0, {"episode": 2, "step": 1})  # new episode: a fresh property, no merge
    assert len(col.buffers[0]) == 1 and col.buffers[0].provenance[0]["merges"] == 0
    col.end_all()
    props = col.archive.to_property_set(N, 6)
    assert [p.name for p in props] == ["crop_000000", "crop_000001", "crop_000002"]
    first = props.properties[0]
    assert first.source == "crop" and first.forbidden_actions == (0,)
    assert first.provenance == {"episode": 0, "step": 7, "env_index": 0, "state": pytest.approx(state(x10=0.05)),
                                "action": 0, "merges": 1}
    assert [p.provenance["env_index"] for p in props] == [0, 0, 1]  # archived in episode-end order
    assert property_set_from_dict(props.to_dict()) == props  # valid version-1 JSON


def test_collector_state_round_trip_archives_the_live_buffers():
    col = CropCollector(rule(), num_envs=2)
    col.observe(0, state(x10=0.05), 0, {"episode": 0, "step": 1})
    col.end_episode(0)
    col.observe(1, state(x10=0.05), 4, {"episode": 1, "step": 3})
    other = CropCollector(rule(), num_envs=2)
    other.load_state_dict(col.state_dict())
    assert len(other.archive) == 2 and other.live_size() == 0
    assert other.archive.action == [0, 4]


def test_empty_archive_is_an_empty_property_set():
    props = CropArchive().to_property_set(N, 6)
    assert len(props) == 0 and props.input_size == N


def test_rule_validation():
    with pytest.raises(ValueError, match="psi"):
        rule(psi=(0.2, 0.1))
    with pytest.raises(ValueError, match="psi_inputs"):
        rule(psi_inputs=(30,))
    with pytest.raises(ValueError, match="eps"):
        rule(eps=-1.0)


def test_train_config_names_the_same_crop_matches():
    from crop_verify.crop import MATCHES
    from crop_verify.rl.config import CROP_MATCHES, ConfigError, TrainConfig

    assert CROP_MATCHES == MATCHES and TrainConfig("e").crop_match == "action"
    assert TrainConfig("e", crop_match="contains").crop_match == "contains"
    with pytest.raises(ConfigError, match="crop_match must be one of action, contains"):
        TrainConfig("e", crop_match="nearest")


def test_collector_step_numbers_episodes_steps_and_env_steps():
    col = CropCollector(rule(), num_envs=3)
    states = np.stack([state(x10=0.05)] * 3)
    assert col.step(states, np.array([0, 1, 2]), np.array([1.0, 0.0, 1.0])).tolist() == [0, 2]
    col.end_episode(2)  # env 2 starts episode 3
    assert col.step(states, np.array([0, 1, 2]), np.array([0.0, 1.0, 1.0]), stepped=np.array([1, 0, 1])).tolist() == [2]
    prov = [p.provenance for p in col.collected().to_property_set(N, 6)]
    assert [(p["episode"], p["step"], p["env_steps"], p["env_index"]) for p in prov] == \
        [(2, 1, 3, 2), (0, 1, 1, 0), (3, 1, 5, 2)]  # archived first, then the live buffers; env 1 did not step
    assert col.env_steps == 5 and col.length.tolist() == [2, 1, 1] and len(col.archive) == 1
    col.step(states, np.array([0, 1, 2]), np.array([1.0, 0.0, 0.0]))  # merged into env 0's live property
    assert col.buffers[0].provenance[0]["merges"] == 1 and prov[1]["merges"] == 0  # what was returned stays
    other = CropCollector(rule(), num_envs=3)
    other.load_state_dict(col.state_dict())  # resumed: the live episodes are cut, new ones numbered after them
    assert other.episode.tolist() == [4, 5, 6] and other.env_steps == 8 and len(other.archive) == 3
