"""SYNC counter (CiA 301) and its echo in TPDO2 (0x2004): TPDOs matched to their SYNC."""
from hil.config import load_config
from hil.session import open_drive


def make_drive(channel):
    cfg = load_config("configs/drives/virtual-servo-inprocess.yaml",
                      [f"drive.bus.channel={channel}"])
    return open_drive(cfg)


def test_echo_matches_and_a_mismatch_is_not_fresh():
    drive = make_drive("sync-counter-test")
    with drive:
        drive.enable()
        for _ in range(300):  # wraps the 1..240 counter
            assert drive.sample().fresh
            drive.command(0.0)
        assert drive.stats["mismatched"] == 0
        core = drive.companions[0].node._core
        real = core.sample_values

        def wrong_echo():
            vals = real()
            vals[(0x2004, 0)] = vals[(0x2004, 0)] % 240 + 1  # as if sampled at another SYNC
            return vals

        core.sample_values = wrong_echo
        assert not drive.sample().fresh
        assert drive.stats["mismatched"] == 1


def test_skipped_cycles_advance_the_servo_plant():
    drive = make_drive("sync-skip-test")
    with drive:
        drive.enable()
        drive.sample()
        plant = drive.companions[0].plant
        steps0 = plant.t
        drive.command(0.0)
        drive.skip(25)
        drive.sample()
        # one normal period plus the 25 skipped, in one SYNC
        assert round((plant.t - steps0) / plant.ts) == 26


def test_sync_counter_arithmetic_wraps_at_240():
    """CiA 301: the counter runs 1..240; the master and the servo count with the same helpers."""
    from drivers.protocol.cia301 import next_sync_counter, sync_counter_steps

    assert next_sync_counter(1) == 2 and next_sync_counter(240) == 1
    assert next_sync_counter(239, 3) == 2
    assert sync_counter_steps(239, 2) == 3 and sync_counter_steps(5, 6) == 1
    assert sync_counter_steps(7, 7) == 240  # a whole turn, never 0
    for count in (1, 100, 240):
        for steps in (1, 17, 240):
            assert sync_counter_steps(count, next_sync_counter(count, steps)) == steps


def test_a_repeated_sync_counter_is_one_period_not_a_whole_turn():
    """A second SYNC producer on the bus (one hub named two ways, two sessions) repeats the
    counter: one period each, counted; the plant never jumps 240 periods under force."""
    drive = make_drive("sync-repeat-test")
    with drive:
        drive.enable()
        drive.sample()
        node = drive.companions[0].node
        plant = drive.companions[0].plant
        steps0 = plant.t
        node._on_sync(node._sync_counter)  # the same counter again
        assert round((plant.t - steps0) / plant.ts) == 1
        assert node.stats["sync_repeated"] == 1
