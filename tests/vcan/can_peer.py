"""Echo peer for the SocketCAN chain test: answers frames on a python-can socketcan bus from its own process.

Each frame (id, data) is answered with (id + 1, inverted data); a standard frame with STOP_ID ends the peer,
which then prints how many frames it answered.
"""
import argparse
import sys

import can

STOP_ID = 0x7FF


def reply_to(msg: can.Message) -> can.Message:
    """The peer's answer to `msg`: next identifier, same format, every data bit inverted."""
    return can.Message(arbitration_id=msg.arbitration_id + 1, is_extended_id=msg.is_extended_id,
                       data=bytes(0xFF - b for b in msg.data))


def serve(channel: str, idle_timeout_s: float) -> int:
    """Answer frames on `channel` until the stop frame; exit status 0, or 2 when idle too long."""
    answered = 0
    with can.Bus(interface="socketcan", channel=channel) as bus:
        print("READY", flush=True)
        while True:
            msg = bus.recv(timeout=idle_timeout_s)
            if msg is None:
                print(f"TIMEOUT after {answered} frames", flush=True)
                return 2
            if msg.arbitration_id == STOP_ID and not msg.is_extended_id:
                print(f"DONE {answered}", flush=True)
                return 0
            bus.send(reply_to(msg))
            answered += 1


def main() -> int:
    """Command line: can_peer.py CHANNEL [--idle-timeout-s S]."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("channel")
    parser.add_argument("--idle-timeout-s", type=float, default=30.0)
    args = parser.parse_args()
    return serve(args.channel, args.idle_timeout_s)


if __name__ == "__main__":
    sys.exit(main())
