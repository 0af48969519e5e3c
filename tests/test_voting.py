"""Agreement rules: exclusion threshold, ignored ballots, re-admission hysteresis, Byzantine tolerance."""

from __future__ import annotations

from collections.abc import Iterable

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from agent.voting import (
    BallotDisposition,
    Tally,
    VotingConfig,
    decide,
    is_clean_support,
    is_exclusion_support,
    max_tolerated_liars,
)
from protocol.messages import Ballot, Suspect

D = BallotDisposition


def ballot(voter: str, epoch: int, *names: str) -> Ballot:
    return Ballot(voter=voter, epoch=epoch, suspects=tuple(Suspect(n, 1.0) for n in names))


def nodes(n: int) -> list[str]:
    return [str(i) for i in range(1, n + 1)]


def run_epoch(tally: Tally, epoch: int, votes: dict[str, Iterable[str]], live: Iterable[str]):
    for voter, names in votes.items():
        tally.add_ballot(ballot(voter, epoch, *names))
    return tally.close_epoch(epoch, set(live))


# ---------------------------------------------------------------------------------------------------
# Thresholds


@pytest.mark.parametrize(
    ("votes", "eligible", "excludes", "clean"),
    [
        (0, 0, False, True),
        (1, 1, True, False),
        (2, 3, False, False),  # exactly two thirds
        (3, 3, True, False),
        (4, 6, False, False),  # exactly two thirds
        (5, 6, True, False),
        (2, 6, False, True),  # exactly one third is clean
        (3, 6, False, False),
        (11, 16, True, False),
        (10, 15, False, False),
    ],
)
def test_thresholds_should_be_strictly_above_two_thirds_and_at_most_one_third(
    votes: int, eligible: int, excludes: bool, clean: bool
) -> None:
    assert is_exclusion_support(votes, eligible) is excludes
    assert is_clean_support(votes, eligible) is clean


def test_max_tolerated_liars_should_follow_three_f_plus_one() -> None:
    assert [max_tolerated_liars(n) for n in (0, 1, 3, 4, 6, 7, 16)] == [0, 0, 0, 1, 1, 2, 5]


# ---------------------------------------------------------------------------------------------------
# Exclusion


def test_all_voters_naming_a_node_should_exclude_it() -> None:
    live = nodes(8)
    verdict = run_epoch(Tally(), 0, {v: ["8"] for v in live}, live)
    assert verdict.excluded == verdict.newly_excluded == frozenset({"8"})
    assert verdict.support["8"] == (7, 7)  # its own naming of itself does not count


def test_eight_voters_naming_an_outside_node_should_exclude_it() -> None:
    live = [*nodes(8), "X"]
    verdict = run_epoch(Tally(), 0, {v: ["X"] for v in nodes(8)}, live)
    assert verdict.excluded == frozenset({"X"})
    assert verdict.support["X"] == (8, 8)


def test_exactly_two_thirds_should_not_exclude_and_one_more_vote_should() -> None:
    live = nodes(7)  # candidate "7" has 6 eligible voters
    exact = decide(0, {v: ["7"] for v in nodes(4)}, set(live))
    assert exact.support["7"] == (4, 6) and exact.excluded == frozenset()
    above = decide(0, {v: ["7"] for v in nodes(5)}, set(live))
    assert above.support["7"] == (5, 6) and above.excluded == frozenset({"7"})


def test_silent_live_voters_should_count_against_exclusion() -> None:
    live = set(nodes(10))
    verdict = decide(0, {v: ["10"] for v in nodes(6)}, live)  # 6 of 9 eligible name "10"
    assert verdict.support["10"] == (6, 9) and not verdict.excluded


@pytest.mark.parametrize("n", [4, 8, 16])
def test_one_liar_naming_an_honest_node_every_epoch_should_never_exclude_it(n: int) -> None:
    live = nodes(n)
    tally = Tally()
    for epoch in range(30):
        verdict = run_epoch(tally, epoch, {"1": ["2"], **{v: [] for v in live[1:]}}, live)
        assert verdict.support["2"] == (1, n - 1)
        assert not verdict.excluded


@pytest.mark.parametrize("n", [4, 5, 7, 8, 10, 13, 16])
def test_f_colluding_liars_should_never_exclude_an_honest_node(n: int) -> None:
    f = max_tolerated_liars(n)
    live = nodes(n)
    liars = live[:f]
    victim = live[-1]
    tally = Tally()
    for epoch in range(20):
        votes = {v: [victim, *live] if v in liars else [] for v in live}  # liars name everyone else too
        verdict = run_epoch(tally, epoch, votes, live)
        assert victim not in verdict.excluded
        assert verdict.support[victim] == (f, n - 1)
        assert not (set(verdict.excluded) - set(liars))


@pytest.mark.parametrize("n", [4, 7, 10, 16])
def test_honest_voters_should_exclude_a_faulty_node_despite_silent_and_lying_voters(n: int) -> None:
    f = max_tolerated_liars(n)
    live = nodes(n)
    faulty = live[0]
    others = live[1:f]  # the other f - 1 faulty voters: silent, or defending the faulty node
    honest = live[f:]
    votes = {v: [faulty] for v in honest} | {v: [] for v in others[: len(others) // 2]}
    verdict = run_epoch(Tally(), 0, votes, live)
    assert verdict.excluded == frozenset({faulty})


# ---------------------------------------------------------------------------------------------------
# Ballots that do not count


def test_an_excluded_nodes_ballots_should_be_ignored() -> None:
    live = nodes(7)
    tally = Tally()
    run_epoch(tally, 0, {v: ["7"] for v in nodes(6)}, live)
    assert tally.excluded == frozenset({"7"})
    # "6" has 5 eligible voters (1-5): 3 counted votes are not enough, the excluded "7" would make 4
    verdict = run_epoch(tally, 1, {"1": ["6"], "2": ["6"], "3": ["6"], "7": ["6", "1", "2"]}, live)
    assert verdict.support["6"] == (3, 5)
    assert "6" not in verdict.excluded
    assert "1" not in verdict.support and "2" not in verdict.support
    assert "7" not in verdict.counted_voters
    assert tally.counters[D.EXCLUDED_VOTER] == 1
    with_excluded_vote = decide(1, {"1": ["6"], "2": ["6"], "3": ["6"], "4": ["6"]}, set(live), {"7"})
    assert with_excluded_vote.excluded == frozenset({"6", "7"})  # a fourth counted vote would exclude it


def test_ballots_from_non_members_should_be_ignored() -> None:
    live = nodes(4)
    tally = Tally()
    votes = {"1": ["4"], **{f"ghost{i}": ["4"] for i in range(10)}}
    verdict = run_epoch(tally, 0, votes, live)
    assert verdict.support["4"] == (1, 3)
    assert not verdict.excluded
    assert tally.counters[D.NOT_LIVE] == 10 and tally.counters[D.COUNTED] == 1


def test_ballots_for_other_epochs_should_be_ignored_and_counted() -> None:
    tally = Tally(VotingConfig(future_epochs=1, stand_epochs=0), first_epoch=5)
    assert tally.add_ballot(ballot("1", 4, "3")) is D.LATE
    assert tally.add_ballot(ballot("2", 7, "3")) is D.EARLY
    assert tally.add_ballot(ballot("2", 6, "3")) is D.ACCEPTED  # held for the next epoch
    verdict = tally.close_epoch(5, {"1", "2", "3"})
    assert "3" not in verdict.support
    assert tally.open_epoch == 6
    assert tally.ballots(6) == {"2": ("3",)}
    assert tally.add_ballot(ballot("1", 5, "3")) is D.LATE
    assert tally.counters[D.LATE] == 2 and tally.counters[D.EARLY] == 1


def test_a_voters_last_ballot_in_an_epoch_should_win() -> None:
    live = nodes(4)
    tally = Tally()
    for v in ("1", "2", "3"):
        assert tally.add_ballot(ballot(v, 0, "4")) is D.ACCEPTED
    assert tally.add_ballot(ballot("3", 0)) is D.REPLACED  # "3" withdraws its accusation
    verdict = tally.close_epoch(0, set(live))
    assert verdict.support["4"] == (2, 3)
    assert not verdict.excluded
    assert tally.counters[D.COUNTED] == 3


def test_overflowing_ballots_should_be_dropped_but_known_voters_may_still_revise() -> None:
    tally = Tally(VotingConfig(max_ballots_per_epoch=2))
    assert tally.add_ballot(ballot("1", 0, "3")) is D.ACCEPTED
    assert tally.add_ballot(ballot("2", 0, "3")) is D.ACCEPTED
    assert tally.add_ballot(ballot("4", 0, "3")) is D.OVERFLOW
    assert tally.add_ballot(ballot("2", 0)) is D.REPLACED
    assert tally.ballots(0) == {"1": ("3",), "2": ()}


def test_a_node_leaving_should_shrink_the_eligible_set() -> None:
    live = set(nodes(7))
    votes = {v: ["7"] for v in nodes(4)}
    assert decide(0, votes, live).support["7"] == (4, 6)
    assert not decide(0, votes, live).excluded
    after_leave = decide(
        0, {**votes, "5": ["1"]}, live - {"5", "6"}
    )  # "5" and "6" left; "5"'s ballot is void
    assert after_leave.support["7"] == (4, 4)
    assert after_leave.excluded == frozenset({"7"})
    assert "1" not in after_leave.support


def test_a_node_leaving_should_not_count_as_a_voter_in_the_tally() -> None:
    tally = Tally()
    verdict = run_epoch(tally, 0, {"1": ["4"], "2": ["4"], "3": ["4"]}, {"1", "2", "4"})
    assert verdict.support["4"] == (2, 2) and verdict.excluded == frozenset({"4"})
    assert tally.counters[D.NOT_LIVE] == 1


def test_a_voters_ballot_should_stand_for_the_following_epochs_until_replaced_or_too_old() -> None:
    live = nodes(4)
    tally = Tally(VotingConfig(stand_epochs=3))
    first = run_epoch(tally, 0, {"1": ["4"], "2": ["4"], "3": ["4"]}, live)
    assert first.newly_excluded == frozenset({"4"})
    for epoch in (1, 2, 3):  # nobody sends: the ballots of epoch 0 stand
        verdict = run_epoch(tally, epoch, {}, live)
        assert verdict.support["4"] == (3, 3) and verdict.clean_runs == {"4": 0}
    assert tally.counters[D.STANDING] == 9
    assert run_epoch(tally, 4, {}, live).clean_runs == {"4": 1}  # 4 epochs old: no longer counted
    assert tally.ballots(5) == {}
    run_epoch(tally, 5, {"1": ["4"], "2": []}, live)  # "2" withdraws; its empty ballot stands as well
    support = run_epoch(tally, 6, {}, live).support["4"]
    assert support == (1, 3)
    assert tally.ballots(7) == {"1": ("4",), "2": ()}


def test_a_late_ballot_should_not_count_for_its_epoch_but_stand_for_the_next() -> None:
    live = nodes(4)
    tally = Tally(VotingConfig(stand_epochs=2))
    run_epoch(tally, 0, {"1": ["4"], "2": ["4"]}, live)
    assert tally.add_ballot(ballot("3", 0, "4")) is D.LATE
    assert tally.add_ballot(ballot("1", 0)) is D.LATE  # not newer than the standing one: ignored
    verdict = run_epoch(tally, 1, {}, live)
    assert verdict.support["4"] == (3, 3) and verdict.newly_excluded == frozenset({"4"})
    assert tally.add_ballot(ballot("2", 9, "1")) is D.EARLY  # too far ahead: never stands
    assert "2" in run_epoch(tally, 2, {}, live).counted_voters
    assert tally.ballots(3) == {}  # every ballot is from epoch 0, three epochs before


def test_ballots_of_a_skipped_epoch_should_stand_for_the_next_one() -> None:
    live = nodes(4)
    tally = Tally(VotingConfig(stand_epochs=2, future_epochs=2))
    for voter in ("1", "2", "3"):
        assert tally.add_ballot(ballot(voter, 1, "4")) is D.ACCEPTED  # held for epoch 1
    verdict = tally.close_epoch(2, set(live))  # epochs 0 and 1 jumped over
    assert tally.counters[D.SKIPPED] == 3 and tally.counters[D.STANDING] == 3
    assert verdict.newly_excluded == frozenset({"4"})


def test_standing_ballots_should_be_kept_for_a_bounded_number_of_voters() -> None:
    tally = Tally(VotingConfig(max_ballots_per_epoch=3))
    for epoch, voter in enumerate(("1", "2", "3", "4")):
        run_epoch(tally, epoch, {voter: ["9"]}, nodes(9))
    assert tally.ballots(4) == {"2": ("9",), "3": ("9",), "4": ("9",)}  # the oldest was dropped


# ---------------------------------------------------------------------------------------------------
# Re-admission


def test_re_admission_should_follow_the_configured_clean_epochs_and_not_before() -> None:
    live = nodes(7)
    tally = Tally(VotingConfig(readmit_after=3, stand_epochs=0))
    run_epoch(tally, 0, {v: ["7"] for v in nodes(6)}, live)
    for epoch, run in ((1, 1), (2, 2)):
        verdict = run_epoch(tally, epoch, {"1": ["7"], "2": ["7"]}, live)  # 2 of 6: at most one third
        assert verdict.excluded == frozenset({"7"}) and verdict.clean_runs == {"7": run}
    verdict = run_epoch(tally, 3, {}, live)
    assert verdict.readmitted == frozenset({"7"}) and verdict.excluded == frozenset()
    assert tally.excluded == frozenset() and tally.clean_runs == {}
    assert "7" in run_epoch(tally, 4, {"7": ["1"]}, live).counted_voters  # votes again


def test_support_above_one_third_should_restart_the_clean_run() -> None:
    live = nodes(7)
    tally = Tally(VotingConfig(readmit_after=2, stand_epochs=0))
    run_epoch(tally, 0, {v: ["7"] for v in nodes(6)}, live)
    assert run_epoch(tally, 1, {}, live).clean_runs == {"7": 1}
    middle = run_epoch(tally, 2, {v: ["7"] for v in nodes(3)}, live)  # 3 of 6: not clean, not exclusion
    assert middle.excluded == frozenset({"7"}) and middle.clean_runs == {"7": 0}
    assert run_epoch(tally, 3, {}, live).excluded == frozenset({"7"})
    assert run_epoch(tally, 4, {}, live).readmitted == frozenset({"7"})


def test_a_gap_in_closed_epochs_should_restart_the_clean_run_and_drop_skipped_ballots() -> None:
    live = nodes(4)
    tally = Tally(VotingConfig(readmit_after=2, future_epochs=3, stand_epochs=0))
    run_epoch(tally, 0, {v: ["4"] for v in nodes(3)}, live)
    assert run_epoch(tally, 1, {}, live).clean_runs == {"4": 1}
    tally.add_ballot(ballot("1", 2, "4"))
    verdict = tally.close_epoch(4, set(live))  # epochs 2 and 3 were never closed
    assert verdict.clean_runs == {"4": 1} and verdict.excluded == frozenset({"4"})
    assert tally.counters[D.SKIPPED] == 1
    assert tally.close_epoch(5, set(live)).readmitted == frozenset({"4"})


def test_closing_an_epoch_twice_should_raise() -> None:
    tally = Tally()
    tally.close_epoch(0, {"1"})
    with pytest.raises(ValueError, match="already closed"):
        tally.close_epoch(0, {"1"})


def test_decide_should_carry_clean_runs_between_epochs() -> None:
    live = set(nodes(4))
    first = decide(10, {}, live, {"4"}, {"4": 1}, readmit_after=3)
    assert first.clean_runs == {"4": 2} and first.excluded == frozenset({"4"}) and first.epoch == 10
    second = decide(11, {}, live, first.excluded, first.clean_runs, readmit_after=3)
    assert second.readmitted == frozenset({"4"}) and second.excluded == frozenset()


def test_decisions_in_one_epoch_should_use_the_excluded_set_from_before() -> None:
    live = set(nodes(4))
    verdict = decide(
        0, {"1": ["4"], "2": ["4"], "3": ["4"], "4": ["1"]}, live, {"3"}, {"3": 0}, readmit_after=1
    )
    assert verdict.readmitted == frozenset({"3"})  # 0 of 3 name "3" this epoch
    assert verdict.support["4"] == (2, 2)  # "3" was still excluded, its ballot did not count
    assert verdict.excluded == frozenset({"4"})


@pytest.mark.parametrize(
    "kwargs",
    [{"readmit_after": 0}, {"future_epochs": -1}, {"max_ballots_per_epoch": 0}, {"stand_epochs": -1}],
)
def test_voting_config_should_reject_bad_values(kwargs: dict) -> None:
    with pytest.raises(ValueError):
        VotingConfig(**kwargs)


# ---------------------------------------------------------------------------------------------------
# Byzantine properties


@st.composite
def byzantine_runs(draw: st.DrawFn):
    n = draw(st.integers(4, 16))
    f = draw(st.integers(0, max_tolerated_liars(n)))
    everyone = nodes(n)
    liars = draw(st.permutations(everyone))[:f]
    honest = [v for v in everyone if v not in liars]
    names = st.sampled_from([*everyone, "ghost"])
    epochs = []
    for _ in range(draw(st.integers(1, 8))):
        liar_votes = {v: draw(st.lists(names, max_size=n)) for v in liars if draw(st.booleans())}
        forged = {"ghost": draw(st.lists(names, max_size=n))}  # a non-member voter
        honest_votes = {
            v: draw(st.lists(st.sampled_from(liars), max_size=f)) if liars else []
            for v in honest
            if draw(st.floats(0, 1)) > 0.2  # some honest ballots are lost
        }
        live_liars = {v for v in liars if draw(st.booleans())}
        epochs.append(({**liar_votes, **forged, **honest_votes}, set(honest) | live_liars))
    readmit_after = draw(st.integers(1, 3))
    return honest, epochs, readmit_after


@pytest.mark.slow
@given(byzantine_runs())
@settings(max_examples=300, deadline=None)
def test_at_most_f_liars_among_3f_plus_1_should_never_exclude_an_honest_node(run) -> None:
    honest, epochs, readmit_after = run
    tally = Tally(VotingConfig(readmit_after=readmit_after))
    for epoch, (votes, live) in enumerate(epochs):
        verdict = run_epoch(tally, epoch, votes, live)
        assert not (verdict.excluded & set(honest)), verdict


@pytest.mark.slow
@given(byzantine_runs())
@settings(max_examples=200, deadline=None)
def test_unanimous_honest_voters_should_exclude_a_liar_whatever_the_other_liars_do(run) -> None:
    honest, epochs, _ = run
    votes, live = epochs[0]
    liars = sorted(live - set(honest))
    if not liars:
        return
    target = liars[0]
    votes = {v: [target] for v in honest} | {v: names for v, names in votes.items() if v not in honest}
    assert target in decide(0, votes, live).excluded


def test_tally_should_say_when_every_given_voter_has_a_ballot_held():
    tally = Tally(first_epoch=4)
    assert not tally.holds_ballots_from(4, {"1"}) and tally.holds_ballots_from(4, set())
    tally.add_ballot(Ballot("1", 4, ()))
    tally.add_ballot(Ballot("3", 4, (Suspect("2", 5.0),)))
    tally.add_ballot(Ballot("2", 5, ()))
    assert tally.holds_ballots_from(4, {"1", "3"}) and tally.holds_ballots_from(4, {"3"})
    assert not tally.holds_ballots_from(4, {"1", "2"})
    assert not tally.holds_ballots_from(5, {"1", "2"}) and tally.holds_ballots_from(5, {"2"})
