"""The controller's digital and analog IO and the speed slider: what the RTDE IO recipes set,
what the world and the operator drive (docs/notes/rtde-protocol.md, variables). Pure
state.

Bit numbering as in actual_digital_*_bits: 0-7 standard, 8-15 configurable, 16-17 tool.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

from robot.mock_ur.events import Emit

DIGITAL_BITS = 18  # standard 0-7, configurable 8-15, tool 16-17
# RTDE input field prefix -> (first bit, width)
_DO_GROUPS = (("standard", 0, 8), ("configurable", 8, 8), ("tool", 16, 2))


class IOState:
    """Digital outputs and inputs (inputs: the world's bits, some forced by the operator),
    the two analog inputs and outputs (V), the speed slider fraction."""

    def __init__(self, emit: Emit) -> None:
        self._emit = emit
        self.reset()

    def reset(self) -> None:
        self.do_bits = 0
        self.di_bits = 0
        self.di_forced: dict[int, bool] = {}
        self.analog_in = [0.0, 0.0]
        self.analog_out = [0.0, 0.0]
        self.speed_fraction = 1.0

    def apply_rtde(self, fields: Mapping[str, object]) -> None:
        """The IO fields of one RTDE input package: masked digital outputs, analog outputs, the
        speed slider (non-finite values are ignored)."""
        for prefix, base, width in _DO_GROUPS:
            mask = fields.get(f"{prefix}_digital_output_mask")
            value = fields.get(f"{prefix}_digital_output")
            if isinstance(mask, int) and isinstance(value, int):
                m = (mask & ((1 << width) - 1)) << base
                self.do_bits = (self.do_bits & ~m) | ((value << base) & m)
        amask = fields.get("standard_analog_output_mask")
        if isinstance(amask, int):
            for i in range(2):
                if amask >> i & 1:
                    val = fields.get(f"standard_analog_output_{i}")
                    if isinstance(val, float) and math.isfinite(val):
                        self.analog_out[i] = val
        if fields.get("speed_slider_mask") == 1:
            frac = fields.get("speed_slider_fraction")
            if isinstance(frac, float) and math.isfinite(frac):
                self.speed_fraction = min(1.0, max(0.0, frac))

    def set_output(self, bit: int, value: bool) -> None:
        self.do_bits = self.do_bits | (1 << bit) if value else self.do_bits & ~(1 << bit)

    def check_bit(self, bit: int, what: str) -> None:
        if not 0 <= bit < DIGITAL_BITS:
            raise ValueError(f"digital {what} bit must be 0..{DIGITAL_BITS - 1}, got {bit}")

    def force_input(self, bit: int, value: bool | None) -> None:
        """Force a digital input on or off; None gives it back to the world."""
        self.check_bit(bit, "input")
        if value is None:
            self.di_forced.pop(bit, None)
        else:
            self.di_forced[bit] = bool(value)

    def update_inputs(self, world_bits: int, names: Mapping[int, str]) -> None:
        """The digital inputs this cycle: the world's bits with the forced ones applied; an
        `io_in` event per bit that changed."""
        di = world_bits
        for bit, val in self.di_forced.items():
            di = di | (1 << bit) if val else di & ~(1 << bit)
        if di != self.di_bits:
            changed = di ^ self.di_bits
            for bit in range(DIGITAL_BITS):
                if changed >> bit & 1:
                    self._emit("io_in", bit=bit, value=bool(di >> bit & 1), name=names.get(bit))
            self.di_bits = di
