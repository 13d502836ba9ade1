"""Underwater acoustic link physics: absorption, path loss, noise, SNR, bit and packet errors.

Pure functions of numbers or numpy arrays (they broadcast), with the formulas and
constants of docs/channel.md "Models": Thorp absorption, Stojanovic's path loss with
practical spreading k = 1.5, Urick's four-component ambient noise, coherent BPSK bit
errors and independent-bit packet errors. A nominal SNR is optimistic; ``snr_penalty_db``
calibrates a penalty so the packet error rate is 50 % at a modem's stated range, and
``logistic_per`` is the simpler cliff with the same 50 % point.

Units: frequency in kHz, distance in m, levels in dB (source level dB re 1 uPa at 1 m,
noise PSD dB re 1 uPa^2/Hz), bandwidth in Hz.

``scipy.special`` (erfc, erfcinv on arrays) is imported by the functions that need it, the
packet-error paths of ``range_model = "snr"``: every process imports this module (with the
scenario's channel parameters), few of them evaluate a bit error rate.
"""

from __future__ import annotations

import numpy as np

SPREADING_PRACTICAL = 1.5


def thorp_absorption_db_per_km(f_khz):
    """Thorp's absorption coefficient 10 log a(f) in dB/km, f in kHz:

    0.11 f^2/(1+f^2) + 44 f^2/(4100+f^2) + 2.75e-4 f^2 + 0.003.
    """
    f2 = np.square(np.asarray(f_khz, dtype=float))
    return 0.11 * f2 / (1.0 + f2) + 44.0 * f2 / (4100.0 + f2) + 2.75e-4 * f2 + 0.003


def path_loss_db(distance_m, f_khz, k: float = SPREADING_PRACTICAL):
    """Stojanovic's path loss 10 log A(l, f) = k 10 log l + (l/1000) 10 log a(f), in dB.

    ``l`` is the distance in m (reference 1 m; distances below 1 m are taken as 1 m so
    the loss is never negative), ``a(f)`` Thorp's absorption in dB/km, ``k`` the
    spreading exponent (1 cylindrical, 2 spherical, 1.5 "practical").
    """
    l = np.maximum(np.asarray(distance_m, dtype=float), 1.0)
    return k * 10.0 * np.log10(l) + (l / 1000.0) * thorp_absorption_db_per_km(f_khz)


def noise_psd_db(f_khz, shipping: float = 0.5, wind_mps: float = 0.0):
    """Urick's ambient noise power spectral density in dB re 1 uPa^2/Hz, f in kHz.

    Sum, in linear power, of:
    turbulence 17 - 30 log f; shipping 40 + 20 (s - 0.5) + 26 log f - 60 log(f + 0.03)
    with shipping activity s in [0, 1]; wind 50 + 7.5 sqrt(w) + 20 log f - 40 log(f + 0.4)
    with wind speed w in m/s; thermal -15 + 20 log f.
    """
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
    """Narrow-band SNR in dB at ``distance_m``:

    SNR = SL - 10 log A(l, f) - N(f) - 10 log B - penalty,

    with ``path_loss_db`` and ``noise_psd_db``; ``penalty_db`` is the calibration of
    ``snr_penalty_db`` (implementation losses the nominal formula ignores).
    """
    return (source_level_db - path_loss_db(distance_m, f_khz, k) - noise_psd_db(f_khz, shipping, wind_mps)
            - 10.0 * np.log10(bandwidth_hz) - penalty_db)


def bpsk_ber(snr_linear):
    """Coherent BPSK bit error probability 0.5 erfc(sqrt(snr)), snr as a linear ratio
    (taken as E_b/N_0: one bit per Hz of bandwidth)."""
    from scipy.special import erfc

    return 0.5 * erfc(np.sqrt(np.maximum(np.asarray(snr_linear, dtype=float), 0.0)))


def packet_error_rate(ber, bits):
    """Packet error rate 1 - (1 - Pb)^bits for independent bit errors.

    Computed as -expm1(bits log1p(-Pb)), accurate for tiny Pb.
    """
    ber = np.clip(np.asarray(ber, dtype=float), 0.0, 1.0)
    with np.errstate(divide="ignore"):
        return -np.expm1(bits * np.log1p(-ber))


def per_at_snr_db(snr_db_value, bits):
    """Packet error rate of a ``bits``-bit BPSK packet at an SNR given in dB."""
    return packet_error_rate(bpsk_ber(10.0 ** (np.asarray(snr_db_value, dtype=float) / 10.0)), bits)


def snr_for_per_db(per: float, bits: int) -> float:
    """The SNR in dB at which a ``bits``-bit BPSK packet has error rate ``per`` (inverse
    of ``per_at_snr_db``): Pb = 1 - (1 - per)^(1/bits), snr = erfcinv(2 Pb)^2."""
    from scipy.special import erfcinv

    pb = -np.expm1(np.log1p(-per) / bits)
    return float(10.0 * np.log10(erfcinv(2.0 * pb) ** 2))


def snr_penalty_db(range_m: float, bits: int, *, f_khz: float, source_level_db: float,
                   bandwidth_hz: float, shipping: float = 0.5, wind_mps: float = 0.0,
                   k: float = SPREADING_PRACTICAL) -> float:
    """Calibration penalty in dB such that a ``bits``-bit packet has PER = 0.5 at
    ``range_m`` (docs/channel.md "Models": the nominal SNR is optimistic). Negative if
    the nominal SNR is pessimistic."""
    nominal = float(snr_db(range_m, f_khz=f_khz, source_level_db=source_level_db, bandwidth_hz=bandwidth_hz,
                           shipping=shipping, wind_mps=wind_mps, k=k))
    return nominal - snr_for_per_db(0.5, bits)


def logistic_per(distance_m, range_m: float, width_m: float):
    """Logistic packet-loss cliff 1 / (1 + exp(-(d - range_m) / width_m)): PER = 0.5
    exactly at ``range_m``, 0.27 / 0.73 one ``width_m`` inside / outside
    (docs/channel.md "Real modems": loss against range is a cliff)."""
    x = (np.asarray(distance_m, dtype=float) - range_m) / width_m
    return 0.5 * (1.0 + np.tanh(0.5 * x))
