"""The phase schedule (SPEC 1): which phases an epoch runs, and what validate refuses."""

import pytest

from simulus.schedule import PhaseConfig, Schedule


def _schedule(**tokenizer) -> Schedule:
    return Schedule(env_steps_per_epoch=100, collection_epochs=10,
                    tokenizer=PhaseConfig(steps=3, batch_size=8, **tokenizer),
                    world_model=PhaseConfig(steps=2, batch_size=4, start_after=1),
                    controller=PhaseConfig(steps=1, batch_size=4, start_after=2))


def test_spec1_a_phase_runs_from_start_after_plus_one_to_stop_after():
    schedule = _schedule(start_after=1, stop_after=3)
    tokenizer_epochs = [n for n in range(1, 11) if any(p == "tokenizer" for p, *_ in schedule.plan(n - 1).phases)]
    assert tokenizer_epochs == [2, 3]
    assert schedule.plan(2).phases == (("tokenizer", 3, 8), ("world_model", 2, 4), ("controller", 1, 4))
    assert schedule.plan(3).phases == (("world_model", 2, 4), ("controller", 1, 4))  # epoch 4: tokenizer stopped


def test_spec1_stop_after_none_trains_to_the_end_as_in_the_paper():
    schedule = _schedule()
    assert all(schedule.plan(e).phases[0] == ("tokenizer", 3, 8) for e in range(0, 50))
    assert PhaseConfig().stop_after is None


@pytest.mark.parametrize("stop_after", [0, 2])
def test_stop_after_not_past_start_after_is_refused(stop_after):
    with pytest.raises(ValueError, match=rf"tokenizer: stop_after \({stop_after}\) must be larger than start_after \(2\)"):
        _schedule(start_after=2, stop_after=stop_after).validate(max_epochs=10)
    _schedule(start_after=2, stop_after=3).validate(max_epochs=10)
