"""The generated delay-trace family and the ping-log converter (hil.traces)."""
import numpy as np
import pytest

from hil.config import read_trace
from hil.traces import KINDS, apply_loss, generate, main, read_ping_log, trace_from_ping


@pytest.mark.parametrize("kind", KINDS)
def test_same_kind_and_seed_give_the_same_trace_and_seeds_differ(kind):
    a, b, c = generate(kind, 3, 10.0), generate(kind, 3, 10.0), generate(kind, 4, 10.0)
    assert np.array_equal(a.forward, b.forward) and np.array_equal(a.backward, b.backward)
    assert not np.array_equal(a.forward, c.forward)
    assert np.all(a.forward >= 0.0) and np.all(a.backward >= 0.0)
    assert np.all(np.diff(a.t) > 0)


def test_route_changes_persist_and_have_the_claimed_size():
    for seed in range(20):
        tr = generate("route", seed, 30.0)
        ev = tr.events["route_changes"]
        assert 2 <= len(ev) <= 4
        for tc, step in ev:
            i = int(round(tc / 0.001))
            before = np.median(tr.rtt[i - 500:i - 10])
            after = np.median(tr.rtt[i + 10:i + 2000])          # still there 2 s later
            assert 0.015 <= abs(step) <= 0.081
            assert after - before == pytest.approx(step, abs=0.004)
        times = [tc for tc, _ in ev]
        assert np.all(np.diff(times) >= 3.0)


def test_jitter_is_ar1_with_the_claimed_spread_and_correlation():
    for seed in range(20):
        tr = generate("jitter", seed, 30.0)
        std, tau = tr.events["jitter_std_s"], tr.events["jitter_tau_s"]
        # the drift is slow: a 1 s moving median removes it
        x = tr.rtt - np.convolve(tr.rtt, np.ones(1001) / 1001, mode="same")
        x = x[1000:-1000]
        assert 0.001 <= std <= 0.005 and 0.005 <= tau <= 0.080
        assert x.std() == pytest.approx(std, rel=0.35)
        lag = max(1, int(round(tau / 0.001)))
        rho = np.corrcoef(x[:-lag], x[lag:])[0, 1]
        assert 0.15 < rho < 0.6                                   # exp(-1) ~ 0.37 at one tau


def test_spikes_are_heavy_tailed_short_and_capped():
    amps = []
    for seed in range(20):
        tr = generate("spikes", seed, 30.0)
        for _, amp, dur in tr.events["spikes"]:
            assert 0.010 <= amp <= 0.200 and 0.005 <= dur <= 0.040
            amps.append(amp)
    amps = np.array(amps)
    assert amps.size > 100
    # Pareto(1.5) from 10 ms: the top 5 % is far above the median (a Gaussian's would not be)
    assert np.percentile(amps, 95) > 4.0 * np.median(amps)


def test_asymmetric_splits_cover_a_wide_range():
    shares = [generate("asym", s, 5.0).events["forward_share"] for s in range(20)]
    assert min(shares) < 0.35 and max(shares) > 0.65


def test_a_loss_burst_is_never_delivered_by_a_newest_only_delay_line():
    from hil._cycle import DelayLine

    t = np.arange(2000) * 0.001
    d = apply_loss(t, np.full(t.size, 0.05), [(0.5, 0.7)])
    line = DelayLine(400, 1)
    delivered = []
    for k in range(t.size):
        line.py_push(k, t[k], d[k], [float(k)])
        if line.py_receive(t[k]):
            delivered.append(int(line.out[0]))
    assert not any(500 <= s < 700 for s in delivered)
    assert 700 in delivered and 499 in delivered


def test_loss_bursts_in_the_loss_kind():
    tr = generate("loss", 1, 30.0)
    bursts = tr.events["loss_forward"] + tr.events["loss_backward"]
    assert bursts
    for t0, t1 in bursts:
        assert 0.019 <= t1 - t0 <= 0.201


@pytest.mark.parametrize("kind", ["loss", "internet"])
def test_without_forward_loss_only_the_forward_bursts_differ(kind):
    for seed in range(5):
        a = generate(kind, seed, 20.0)
        b = generate(kind, seed, 20.0, forward_loss=False)
        assert np.array_equal(a.backward, b.backward) and a.events == b.events
        inside = np.zeros(a.t.size, dtype=bool)
        for t0, t1 in a.events["loss_forward"]:
            inside[int(round(t0 / 0.001)):int(round(t1 / 0.001))] = True
        assert np.array_equal(a.forward[~inside], b.forward[~inside])
        assert np.all(a.forward[inside] > b.forward[inside])   # held until after the burst


def test_written_trace_reads_back_as_a_link_trace(tmp_path):
    tr = generate("internet", 0, 5.0)
    table = read_trace(str(tr.write_csv(tmp_path / "x.csv")))
    assert np.allclose(table["forward"], tr.forward, atol=1e-6)
    assert np.allclose(table["backward"], tr.backward, atol=1e-6)


PING_D = """PING example.org (93.184.216.34) 56(84) bytes of data.
[1700000000.120000] 64 bytes from 93.184.216.34: icmp_seq=1 ttl=57 time=120 ms
[1700000000.225000] 64 bytes from 93.184.216.34: icmp_seq=2 ttl=57 time=125 ms
[1700000000.400000] no answer yet for icmp_seq=3
[1700000000.430000] 64 bytes from 93.184.216.34: icmp_seq=4 ttl=57 time=130 ms
[1700000000.520000] 64 bytes from 93.184.216.34: icmp_seq=5 ttl=57 time=120 ms
"""


def test_ping_d_output_is_read_with_send_times_and_lost_probes(tmp_path):
    p = tmp_path / "ping.txt"
    p.write_text(PING_D)
    t, rtt = read_ping_log(p)
    assert np.allclose(t, [0.0, 0.1, 0.2, 0.3, 0.4], atol=1e-6)
    assert np.isnan(rtt[2])
    assert np.allclose(rtt[[0, 1, 3, 4]], [0.120, 0.125, 0.130, 0.120])


def test_ping_csv_converts_to_a_trace_with_the_split_and_a_loss_burst(tmp_path):
    log = tmp_path / "ping.csv"
    log.write_text("# probes every 20 ms\nt,rtt\n0.00,0.100\n0.02,0.104\n0.04,\n0.06,0.112\n"
                   "0.08,0.100\n0.10,0.100\n")
    out = tmp_path / "trace.csv"
    assert main(["from-ping", str(log), str(out), "--forward-share", "0.4"]) == 0
    table = read_trace(str(out))
    t = table["t"]
    i = int(round(0.01 / 0.001))
    assert table["forward"][i] == pytest.approx(0.4 * 0.102, abs=1e-6)
    assert table["backward"][i] == pytest.approx(0.6 * 0.102, abs=1e-6)
    # the lost probe at 40 ms: backward packets sent over [40, 60) ms are never delivered
    burst = (t >= 0.04) & (t < 0.06)
    arrive = t + table["backward"]
    assert np.all(arrive[burst] > arrive[int(round(0.06 / 0.001))])


def test_bad_ping_logs_are_rejected(tmp_path):
    p = tmp_path / "bad.csv"
    p.write_text("t,rtt\n0.0,0.1\n0.0,0.1\n")
    with pytest.raises(ValueError, match="increasing"):
        read_ping_log(p)
    p.write_text("hello\n")
    with pytest.raises(ValueError):
        read_ping_log(p)
    assert trace_from_ping(np.array([0.0, 0.01]), np.array([0.1, 0.1])).t.size == 11
