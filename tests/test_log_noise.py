"""Error paths say each thing once, at the level it deserves (issue 21 nits): a disable that
fails is warned about once, not again when close() retries it; canopen's own ERROR line for an
SDO transfer it aborts (the drive's error already says it) is shown only with -vv."""
import logging

from drivers.protocol.drive import DriveError
from hil.config import load_config
from virtual_servo.direct import DirectDrive


class _StuckDrive(DirectDrive):
    def _disable(self):
        raise DriveError("no answer to the controlword")


def _drive():
    cfg = load_config("configs/scenarios/thesis2-smith-right-delay.yaml")
    d = DirectDrive.from_config(cfg)
    return _StuckDrive(d.plant, cfg.sample_time_s, cfg.safety.force_limit_N)


def test_a_failed_disable_is_warned_once(caplog):
    d = _drive()
    d.open()
    d.enable()
    with caplog.at_level(logging.INFO, logger="drivers"):
        d.disable()
        d.close()  # retries the disable: it fails again, said at debug level only
    warned = [r for r in caplog.records if "disable failed" in r.getMessage()
              and r.levelno >= logging.WARNING]
    assert len(warned) == 1, [r.getMessage() for r in caplog.records]


def test_a_disable_failing_again_after_a_new_enable_is_warned_again(caplog):
    d = _drive()
    d.open()
    with caplog.at_level(logging.WARNING, logger="drivers"):
        for _ in range(2):
            d.enable()
            d.disable()
    assert sum("disable failed" in r.getMessage() for r in caplog.records) == 2


def test_canopen_sdo_abort_error_is_quiet_unless_debugging(caplog):
    import drivers.canopen_drive  # noqa: F401 (installs the filter)

    lg = logging.getLogger("canopen.sdo.client")
    with caplog.at_level(logging.WARNING):
        lg.error("Transfer aborted by client with code 0x%08X", 0x05040000)
        lg.error("Block transfer was not finished")  # another error: kept
    texts = [r.getMessage() for r in caplog.records]
    assert texts == ["Block transfer was not finished"], texts
    with caplog.at_level(logging.DEBUG):
        lg.error("Transfer aborted by client with code 0x%08X", 0x05040000)
    assert any("Transfer aborted" in r.getMessage() and r.levelno == logging.DEBUG
               for r in caplog.records)
