"""Acoustic channel models (filled in by the channel issue). Parameters first."""

from __future__ import annotations

from dataclasses import dataclass, field


def _f(default, doc: str, unit: str = "", **limits):
    return field(default=default, metadata={"doc": doc, "unit": unit, **limits})


SCHEDULES = ("every_step", "period", "tdma")
RANGE_MODELS = ("none", "hard", "snr")


@dataclass(frozen=True, slots=True)
class ChannelParams:
    """Acoustic channel between every sender-receiver pair (CHANNEL_NOTES).

    All defaults give the paper's perfect channel: every packet delivered at the next
    control step, no loss.
    """

    sound_speed_mps: float = _f(1500.0, "propagation speed", "m/s", min=0.0, min_exclusive=True)
    propagation: bool = _f(False, "add the physical delay distance / sound speed + air time")
    bitrate_bps: float = _f(0.0, "modem bit rate for air time (0: no air time)", "bit/s", min=0.0)
    preamble_s: float = _f(0.0, "per-packet preamble", "s", min=0.0)
    latency_s: float = _f(0.0, "fixed delay on top of the physical ones", "s", min=0.0)
    jitter_s: float = _f(0.0, "uniform jitter [0, jitter_s] added to the delay", "s", min=0.0)
    dropout: float = _f(0.0, "independent loss probability, or mean loss rate with bursts", "", min=0.0, max=1.0)
    burst_len: float = _f(1.0, "Gilbert-Elliott mean burst length in packets (1: independent)", "packets", min=1.0)
    range_model: str = _f("none", "range loss model", "", choices=RANGE_MODELS)
    range_m: float = _f(0.0, "hard cutoff, or 50 % PER range for 'snr' (0: unlimited)", "m", min=0.0)
    duplicate: float = _f(0.0, "duplication probability", "", min=0.0, max=1.0)
    reorder: float = _f(0.0, "probability a packet is held back an extra delay", "", min=0.0, max=1.0)
    corrupt: float = _f(0.0, "probability of flipped bytes (decoders must reject)", "", min=0.0, max=1.0)
    schedule: str = _f("every_step", "transmit schedule", "", choices=SCHEDULES)
    period_s: float = _f(0.0, "fixed transmit period for schedule='period'", "s", min=0.0)
    slot_s: float = _f(0.0, "TDMA slot length for schedule='tdma'", "s", min=0.0)
