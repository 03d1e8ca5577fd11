"""The ROS tests' domain: never one that another DDS participant on this host uses."""

import collections
import fcntl
import os
import socket

import ros_helpers


def _rtps_port(domain: int) -> int:
    return 7400 + 250 * domain + 10  # the first participant's discovery port


def test_a_bound_port_of_its_range_marks_a_domain_in_use():
    for domain in range(1, 101):
        if not ros_helpers._domain_in_use(domain, ros_helpers._bound_udp_ports()):
            break
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.bind(('127.0.0.1', _rtps_port(domain)))
        assert ros_helpers._domain_in_use(domain, ros_helpers._bound_udp_ports())
    assert not ros_helpers._domain_in_use(domain, {_rtps_port(domain) - 250})


def test_only_a_free_and_unclaimed_domain_is_taken(monkeypatch, tmp_path):
    free = {17, 42}
    monkeypatch.setattr(ros_helpers, '_bound_udp_ports',
                        lambda: {_rtps_port(d) for d in range(1, 101) if d not in free})
    monkeypatch.setattr(ros_helpers, '_CLAIM_DIR', tmp_path)
    monkeypatch.setattr(ros_helpers, '_claims', collections.deque())
    # another test run holds the claim on 17
    other = os.open(tmp_path / '17.lock', os.O_RDWR | os.O_CREAT)
    fcntl.flock(other, fcntl.LOCK_EX | fcntl.LOCK_NB)
    try:
        assert ros_helpers.next_domain_id() == 42
        fcntl.flock(other, fcntl.LOCK_UN)
        assert ros_helpers.next_domain_id() == 17  # 42 is this process's now
    finally:
        os.close(other)
        for _, fd in ros_helpers._claims:
            os.close(fd)
