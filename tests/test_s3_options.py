"""The s3 tracker's options: one group per stage, flat keywords, every field checked, and
settings that would do nothing refused."""

from dataclasses import fields

import pytest

from s3tracker.errors import InputError
from s3tracker.tracking import TRACKERS
from s3tracker.tracking.s3 import S3Options, idle_options
from s3tracker.tracking.s3.groups import FineOptions, SupportOptions
from s3tracker.tracking.s3.options import DEFAULTS, FLAT, GROUPS


def test_every_flat_keyword_belongs_to_exactly_one_group():
    names = [f.name for cls in GROUPS.values() for f in fields(cls)]
    assert len(names) == len(set(names)) == len(FLAT) == 49
    assert set(S3Options().flat()) == set(FLAT) and S3Options().flat() == DEFAULTS


def test_flat_keywords_and_whole_groups_build_the_same_options():
    flat = S3Options(support=False, fine_threshold=1.5)
    grouped = S3Options(neighbours=SupportOptions(support=False), fine_stage=FineOptions(fine_threshold=1.5))
    assert flat == grouped and hash(flat) == hash(grouped)
    assert flat.neighbours.support is False and flat.fine_stage.fine_threshold == 1.5
    assert S3Options(fine_stage=FineOptions(chain_step=4.0), references="direct").fine_stage == \
        FineOptions(chain_step=4.0, references="direct")                 # a flat keyword amends its group


@pytest.mark.parametrize("bad, word", [({"radius": -1}, "radius"), ({"logit_scale": 0}, "logit_scale"),
                                       ({"fine_threshold": 0}, "fine_threshold"), ({"max_refine": 0, "refine": True},
                                                                                    "max_refine"),
                                       ({"classifier_threshold": 1.5}, "classifier_threshold"),
                                       ({"classifier_threshold": 0.99}, "refind_threshold"),
                                       ({"cycle_threshold": -1, "fine": False}, "cycle_threshold"),
                                       ({"refind_every": 0}, "refind_every"), ({"consensus_share": 0}, "consensus_share"),
                                       ({"guess": "sideways"}, "guess"), ({"references": 1}, "references"),
                                       ({"motion_tau": -1.0}, "motion_tau"), ({"motion_memory": 0}, "motion_memory"),
                                       ({"recent_threshold": 1.5}, "recent_threshold"),
                                       ({"anchor_cycle": 0.0}, "anchor_cycle"), ({"own_look": 2.0}, "own_look"),
                                       ({"query_beats_track": 1}, "query_beats_track"),
                                       ({"direct_tolerance": -1.0}, "direct_tolerance"),
                                       ({"fine": 1}, "fine"), ({"no_such_option": 1}, "no_such_option"),
                                       ({"neighbours": FineOptions()}, "neighbours")])
def test_every_field_is_checked_with_a_message_naming_it(bad, word):
    with pytest.raises(InputError, match=word):
        S3Options(**bad)


@pytest.mark.parametrize("given, idle", [({"fine": False, "chain_step": 4.0}, "chain_step"),
                                         ({"support": False, "own_after": 2}, "own_after"),
                                         ({"slip_threshold": 0.0, "own_after": 2}, "own_after"),
                                         ({"fine": False, "own_track": False}, "own_track"),
                                         ({"own_track": False, "own_look": 0.8}, "own_look"),
                                         ({"support": False, "motion_tau": 1.0}, "motion_tau"),
                                         ({"appearance_lag": 0, "recent_threshold": 0.8}, "recent_threshold"),
                                         ({"motion_tau": 0.0, "motion_memory": 4}, "motion_memory"),
                                         ({"visibility": False, "max_anchors": 4}, "max_anchors"),
                                         ({"visibility": False, "redetect_visible": False}, "redetect_visible"),
                                         ({"redetect_every": 0, "consensus_share": 0.8}, "consensus_share"),
                                         ({"references": "direct", "milestone_every": 4}, "milestone_every"),
                                         ({"cycle_threshold": 3.0}, "cycle_threshold"),
                                         ({"max_refine": 1.0}, "max_refine"),
                                         ({"fine": False, "query_cycle": 2.0}, "query_cycle"),
                                         ({"visibility": False, "anchor_beats_track": True}, "anchor_beats_track"),
                                         ({"redetect_every": 0, "query_beats_track": False}, "query_beats_track"),
                                         ({"references": "direct", "direct_tolerance": 0.0}, "direct_tolerance"),
                                         ({"fine": False, "guess": "velocity"}, "guess"),
                                         ({"cycle_override": False, "override_threshold": 0.8}, "override_threshold")])
def test_a_setting_that_would_do_nothing_is_refused(given, idle):
    assert list(idle_options(given)) == [idle]
    with pytest.raises(InputError, match=f"would do nothing: {idle} "):
        S3Options(**given)


def test_the_registered_variants_and_their_defaults_are_accepted():
    for name in ("s3", "s3-lk", "s3-novis", "s3-coarse"):
        assert not idle_options(TRACKERS[name].defaults)
    assert S3Options(visibility=False, max_anchors=2) == S3Options(visibility=False)     # a default is not idle
    assert S3Options(fine=False, cycle_threshold=3.0).check.cycle_threshold == 3.0
