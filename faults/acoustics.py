"""Underwater acoustic link physics (docs/channel.md "Models"): Thorp absorption, Stojanovic path
loss, Urick noise, SNR, coherent BPSK bit errors, packet errors, the SNR calibration and the
logistic cliff. Pure functions of numbers or numpy arrays (they broadcast); frequency in kHz,
distance in m, levels in dB, bandwidth in Hz. ``scipy.special`` is imported only by the
functions of ``range_model = "snr"`` (few processes evaluate a bit error rate)."""

from __future__ import annotations

import numpy as np

SPREADING_PRACTICAL = 1.5


def thorp_absorption_db_per_km(f_khz):
    """Thorp's absorption 10 log a(f), dB/km: 0.11 f^2/(1+f^2) + 44 f^2/(4100+f^2) + 2.75e-4 f^2 + 0.003."""
    f2 = np.square(np.asarray(f_khz, dtype=float))
    return 0.11 * f2 / (1.0 + f2) + 44.0 * f2 / (4100.0 + f2) + 2.75e-4 * f2 + 0.003


def path_loss_db(distance_m, f_khz, k: float = SPREADING_PRACTICAL):
    """Stojanovic's path loss 10 log A(l, f) = k 10 log l + (l/1000) 10 log a(f), dB (l in m, at
    least 1 m so the loss is never negative; k: 1 cylindrical, 2 spherical, 1.5 practical)."""
    l = np.maximum(np.asarray(distance_m, dtype=float), 1.0)
    return k * 10.0 * np.log10(l) + (l / 1000.0) * thorp_absorption_db_per_km(f_khz)


def noise_psd_db(f_khz, shipping: float = 0.5, wind_mps: float = 0.0):
    """Urick's ambient noise PSD, dB re 1 uPa^2/Hz: turbulence, shipping (activity s in [0, 1]),
    wind (w in m/s) and thermal noise summed in linear power (docs/channel.md "Models")."""
    f = np.asarray(f_khz, dtype=float)
    lf = np.log10(f)
    turbulence = 17.0 - 30.0 * lf
    ship = 40.0 + 20.0 * (shipping - 0.5) + 26.0 * lf - 60.0 * np.log10(f + 0.03)
    wind = 50.0 + 7.5 * np.sqrt(wind_mps) + 20.0 * lf - 40.0 * np.log10(f + 0.4)
    thermal = -15.0 + 20.0 * lf
    total = sum(10.0 ** (c / 10.0) for c in (turbulence, ship, wind, thermal))
    return 10.0 * np.log10(total)


def snr_db(distance_m, *, f_khz: float, source_level_db: float, bandwidth_hz: float,
           shipping: float = 0.5, wind_mps: float = 0.0, k: float = SPREADING_PRACTICAL,
           penalty_db: float = 0.0):
    """Narrow-band SNR = SL - 10 log A(l, f) - N(f) - 10 log B - penalty, dB (``penalty_db``: the
    calibration of ``snr_penalty_db``)."""
    return (source_level_db - path_loss_db(distance_m, f_khz, k) - noise_psd_db(f_khz, shipping, wind_mps)
            - 10.0 * np.log10(bandwidth_hz) - penalty_db)


def bpsk_ber(snr_linear):
    """Coherent BPSK bit error 0.5 erfc(sqrt(snr)), snr linear (as E_b/N_0: one bit per Hz)."""
    from scipy.special import erfc

    return 0.5 * erfc(np.sqrt(np.maximum(np.asarray(snr_linear, dtype=float), 0.0)))


def packet_error_rate(ber, bits):
    """Packet error rate 1 - (1 - Pb)^bits of independent bit errors, as -expm1(bits log1p(-Pb))."""
    ber = np.clip(np.asarray(ber, dtype=float), 0.0, 1.0)
    with np.errstate(divide="ignore"):
        return -np.expm1(bits * np.log1p(-ber))


def per_at_snr_db(snr_db_value, bits):
    """Packet error rate of a ``bits``-bit BPSK packet at an SNR given in dB."""
    return packet_error_rate(bpsk_ber(10.0 ** (np.asarray(snr_db_value, dtype=float) / 10.0)), bits)


def snr_for_per_db(per: float, bits: int) -> float:
    """The SNR (dB) of error rate ``per`` for ``bits`` bits: Pb = 1 - (1 - per)^(1/bits), snr = erfcinv(2 Pb)^2."""
    from scipy.special import erfcinv

    pb = -np.expm1(np.log1p(-per) / bits)
    return float(10.0 * np.log10(erfcinv(2.0 * pb) ** 2))


def snr_penalty_db(range_m: float, bits: int, *, f_khz: float, source_level_db: float,
                   bandwidth_hz: float, shipping: float = 0.5, wind_mps: float = 0.0,
                   k: float = SPREADING_PRACTICAL) -> float:
    """The penalty (dB) that puts PER = 0.5 at ``range_m`` for ``bits`` bits (docs/channel.md "Models")."""
    nominal = float(snr_db(range_m, f_khz=f_khz, source_level_db=source_level_db, bandwidth_hz=bandwidth_hz,
                           shipping=shipping, wind_mps=wind_mps, k=k))
    return nominal - snr_for_per_db(0.5, bits)


def logistic_per(distance_m, range_m: float, width_m: float):
    """The logistic loss cliff 1 / (1 + exp(-(d - range_m) / width_m)): PER = 0.5 at ``range_m``."""
    x = (np.asarray(distance_m, dtype=float) - range_m) / width_m
    return 0.5 * (1.0 + np.tanh(0.5 * x))


def half_loss_range_m(range_m: float, bits: int, ref_bits: int, *, f_khz: float, source_level_db: float,
                      bandwidth_hz: float, shipping: float = 0.5, wind_mps: float = 0.0,
                      k: float = SPREADING_PRACTICAL) -> float:
    """The distance at which a ``bits``-bit packet is lost with probability 1/2, on the SNR
    model calibrated so that a ``ref_bits``-bit packet is at ``range_m`` (``snr_penalty_db``):
    the SNR falls with distance, so the root of SNR(d) = ``snr_for_per_db(0.5, bits)`` is
    bracketed by [1 m, range_m] for ``bits >= ref_bits`` and found by bisection (1 cm)."""
    kw = dict(f_khz=f_khz, source_level_db=source_level_db, bandwidth_hz=bandwidth_hz, shipping=shipping,
              wind_mps=wind_mps, k=k)
    penalty = snr_penalty_db(range_m, ref_bits, **kw)
    need = snr_for_per_db(0.5, bits)
    lo, hi = 1.0, float(range_m) * max(1.0, ref_bits / bits) * 4.0
    while hi - lo > 0.01:
        mid = 0.5 * (lo + hi)
        if float(snr_db(mid, penalty_db=penalty, **kw)) >= need:
            lo = mid
        else:
            hi = mid
    return lo
