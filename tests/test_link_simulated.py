import numpy as np

from formflight.command import CMD
from formflight.interfaces.link.simulated import LC, LR, generate_loss, receive, send
from formflight.scenario import Link


def test_latency_and_newest_packet_wins():
    n = 1
    lring = np.zeros((n, 8, LR.SIZE))
    lcount = np.zeros((n, LC.SIZE), dtype=np.int64)
    cmd = np.zeros((n, CMD.SIZE))
    lost = np.zeros((100, n), dtype=np.uint8)
    for k in range(3):
        cmd[0, CMD.THRUST] = float(k)  # thrust marks the packet
        send(cmd, 0, lring, lcount, k, 0.02 * k, 0.01, lost)
    assert receive(lring, lcount, 0, 0.005) == -1  # nothing has arrived yet
    slot = receive(lring, lcount, 0, 0.035)  # packets 0 (0.01) and 1 (0.03) have arrived
    assert lring[0, slot, LR.CMD + CMD.THRUST] == 1.0
    assert receive(lring, lcount, 0, 0.036) == -1
    slot = receive(lring, lcount, 0, 0.06)
    assert lring[0, slot, LR.CMD + CMD.THRUST] == 2.0


def test_lost_packets_never_arrive():
    lring = np.zeros((1, 8, LR.SIZE))
    lcount = np.zeros((1, LC.SIZE), dtype=np.int64)
    lost = np.ones((10, 1), dtype=np.uint8)
    send(np.ones((1, CMD.SIZE)), 0, lring, lcount, 0, 0.0, 0.0, lost)
    assert receive(lring, lcount, 0, 1.0) == -1


def test_loss_rate():
    loss = generate_loss(Link(loss=0.1).config(), 100000, 2, np.random.default_rng(0))
    assert abs(loss.mean() - 0.1) < 0.005
