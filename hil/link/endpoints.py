"""Link addresses and the transport each one opens: ``udp://HOST:PORT`` (:mod:`hil.link.udp`)
or ``zenoh+tcp://HOST:PORT[/PREFIX]`` (:mod:`hil.link.zenoh_link`). The two nodes of a split
loop use one of these; the address says which."""
from __future__ import annotations

from urllib.parse import urlsplit

from hil.link.transport import Transport
from hil.link.udp import AddressError, check_address

#: link.transport -> the address schemes it takes
SCHEMES = {"udp": ("udp",), "zenoh": ("zenoh+tcp", "zenoh+udp")}


def transport_of(text: str) -> str:
    """The transport an address names (``udp`` or ``zenoh``); one-line error otherwise."""
    scheme = urlsplit(text).scheme
    for kind, schemes in SCHEMES.items():
        if scheme in schemes:
            return kind
    raise AddressError(f"link address {text!r}: expected udp://HOST:PORT or "
                       f"zenoh+tcp://HOST:PORT[/PREFIX]")


def check_link_address(text: str, psk: bytes, role: str, transport: str | None = None) -> str:
    """Check ``text`` (its form, and loopback unless a key is given) and that it is an address
    of ``transport`` when one is named; returns the transport it names."""
    kind = transport_of(text)
    if transport is not None and kind != transport:
        raise AddressError(f"{role} {text}: a {kind} address, but link.transport is "
                           f"{transport}")
    if kind == "udp":
        check_address(text, psk, role)
    else:
        from hil.link.zenoh_link import check_zenoh_address

        check_zenoh_address(text, psk, role)
    return kind


def robot_transport(listen: str, psk: bytes) -> Transport:
    """The robot node's transport, serving ``listen``."""
    if transport_of(listen) == "udp":
        from hil.link.udp import UdpTransport

        return UdpTransport(check_address(listen, psk, "--listen"), psk)
    from hil.link.zenoh_link import ZenohTransport, check_zenoh_address

    return ZenohTransport(check_zenoh_address(listen, psk, "--listen"), psk, role="robot")


def master_transport(robot: str, bind: str, psk: bytes) -> Transport:
    """The master's transport to the robot node at ``robot`` (``bind``: this node's own UDP
    address; a zenoh master listens nowhere)."""
    if transport_of(robot) == "udp":
        from hil.link.udp import UdpTransport

        return UdpTransport(check_address(bind, psk, "link.bind"), psk,
                            peer=check_address(robot, psk, "link.robot"))
    from hil.link.zenoh_link import ZenohTransport, check_zenoh_address

    return ZenohTransport(check_zenoh_address(robot, psk, "link.robot"), psk, role="master")

