"""Sensor fault detection for the DAQ backend (ROS-free).

Checked on every scan, per input channel, in this order (the first that holds is reported):

``rail``          the reading is within ``fault_detection.rail_margin_counts`` of count 0 or full
                  scale: an open wire (live-zero transducers read 0 V), a short, or a saturated sensor
``out_of_range``  the physical value is outside ``physical_min .. physical_max``
``rate``          |change| / elapsed time since the previous good reading exceeds ``max_rate`` (spikes);
                  the elapsed time is the sample periods between the two scans or, when the caller
                  gives it (a device that does not pace the plant by its scans: a rig, the wall-clock
                  emulator), the time that really passed if longer: a late scan finds the plant
                  further on, which is no spike
``frozen``        ``frozen_samples`` identical readings in a row (a stuck converter or sensor; only on
                  channels whose noise makes exact repeats impossible, e.g. the pressures)
``missed``        the scan did not complete, ``fault_detection.missed_samples_limit + 1`` times in a row
``device``        the device failed (lost contact, error on write)

Detection is at the scan that shows the condition, so rail, out-of-range, rate and missed faults
are seen at the first faulty sample; a frozen sensor by definition only after ``frozen_samples``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional, Sequence

from .calibration import INPUTS, DaqConfig

KINDS = ("rail", "out_of_range", "rate", "frozen", "missed", "device")


@dataclass(frozen=True)
class SensorFault:
    kind: str          # one of KINDS
    channel: str       # input channel name, or 'device'
    sample: int        # driver sample index of the detection
    detail: str

    def __str__(self) -> str:
        return f"sensor fault ({self.kind}): {self.channel} {self.detail} at sample {self.sample}"


class SensorFaultDetector:
    """Per-channel state of the checks above; :meth:`check` once per good scan, :meth:`missed` per failed one."""

    def __init__(self, daq: DaqConfig, period_s: float):
        self.names = tuple(INPUTS)
        self.cal = tuple(daq.inputs[n] for n in self.names)
        self.chan = tuple(c.channel_spec(n) for n, c in zip(self.names, self.cal))
        self.margin = daq.faults.rail_margin_counts
        self.missed_limit = daq.faults.missed_samples_limit
        self.T = period_s
        n = len(self.names)
        self._prev_phys = [math.nan] * n
        self._prev_k = -1
        self._prev_volts = [math.nan] * n
        self._same = [0] * n
        self.missed_streak = 0
        self.missed_total = 0

    def check(self, k: int, volts: Sequence[float], phys: Sequence[float],
              elapsed_s: Optional[float] = None) -> Optional[SensorFault]:
        """The first fault this scan shows (or None). ``elapsed_s``: the time since the previous good
        scan, if known (wall-clock devices); the rate check uses it when it exceeds the sample periods."""
        self.missed_streak = 0
        found = None
        dt = (k - self._prev_k) * self.T if self._prev_k >= 0 else math.nan
        if elapsed_s is not None and elapsed_s > dt:
            dt = elapsed_s
        for i, (name, cal, ch) in enumerate(zip(self.names, self.cal, self.chan)):
            v, x = volts[i], phys[i]
            same = self._same[i] + 1 if v == self._prev_volts[i] else 0
            self._same[i] = same
            if found is not None:
                continue
            counts = ch.to_counts(v)
            if counts <= self.margin or counts >= ch.maxdata - self.margin:
                found = SensorFault("rail", name, k, f"at the rail ({v:.4g} V, count {counts} of {ch.maxdata}: "
                                                     "open wire, short or saturated sensor)")
            elif not cal.physical_min <= x <= cal.physical_max:
                found = SensorFault("out_of_range", name, k, f"out of range ({x:.6g} {cal.units}; plausible "
                                                             f"{cal.physical_min:g} .. {cal.physical_max:g})")
            elif cal.max_rate > 0 and math.isfinite(self._prev_phys[i]) and abs(x - self._prev_phys[i]) > cal.max_rate * dt:
                rate = abs(x - self._prev_phys[i]) / dt
                found = SensorFault("rate", name, k, f"implausible rate of change ({rate:.3g} {cal.units}/s > "
                                                     f"max_rate {cal.max_rate:g}: a spike?)")
            elif cal.frozen_samples and same + 1 >= cal.frozen_samples:
                found = SensorFault("frozen", name, k, f"frozen ({same + 1} identical readings of {v:.6g} V)")
        self._prev_volts[:] = volts
        self._prev_phys[:] = phys
        self._prev_k = k
        return found

    def missed(self, k: int, why: str) -> Optional[SensorFault]:
        self.missed_streak += 1
        self.missed_total += 1
        if self.missed_streak > self.missed_limit:
            return SensorFault("missed", "device", k, f"missed {self.missed_streak} scan(s) in a row ({why})")
        return None
