"""The RTDE general-purpose registers (48 int and 48 double each way) as the `rtde_control`
script uses them: the command register, its arguments, the control state, the results and the
async progress word (docs/notes/rtde-protocol.md, the control script and its register protocol). Pure state; every
write is mirrored into the RTDE output values.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping

N_REGISTERS = 48
READY, DONE = 1, 2  # output_int_register_<offset>: the control state


class Registers:
    """Input and output registers; the script's view starts at `offset` (0, or 24 with
    FLAG_UPPER_RANGE_REGISTERS)."""

    def __init__(self, values: dict[str, object]) -> None:
        self.values = values
        self.offset = 0
        self.op_id = 0  # async operation id, bits 24-30 of the progress word
        self.write_count = 0  # progress word writes, bits 16-22
        # how often the client wrote each input int register (the same command again counts); never
        # reset, so a script's "written since I started" survives a clear
        self.in_int_writes = [0] * N_REGISTERS
        self.clear()

    def clear(self) -> None:
        """Every register zero (the offset, the progress counters and the write counts stay)."""
        self.in_int = [0] * N_REGISTERS
        self.in_dbl = [0.0] * N_REGISTERS
        self.out_int = [0] * N_REGISTERS
        self.out_dbl = [0.0] * N_REGISTERS
        for i in range(N_REGISTERS):
            self.values[f"output_int_register_{i}"] = self.out_int[i]
            self.values[f"output_double_register_{i}"] = self.out_dbl[i]
            self.values[f"input_int_register_{i}"] = self.in_int[i]
            self.values[f"input_double_register_{i}"] = self.in_dbl[i]

    def restart(self, offset: int) -> None:
        """A new program: its offset, the progress counters from zero."""
        self.offset = offset
        self.op_id = 0
        self.write_count = 0

    # ------------------------------------------------------------------ client -> script

    def write_inputs(self, fields: Mapping[str, object]) -> bool:
        """Store the register fields of one input package; True when it wrote the command
        register (what kicks the watchdog)."""
        command_written = False
        for name, val in fields.items():
            if name.startswith("input_int_register_"):
                i = int(name.rsplit("_", 1)[1])
                self.in_int[i] = int(val)  # type: ignore[call-overload]
                self.in_int_writes[i] += 1
                self.values[name] = int(val)  # type: ignore[call-overload]
                command_written = command_written or i == self.offset
            elif name.startswith("input_double_register_"):
                i = int(name.rsplit("_", 1)[1])
                self.in_dbl[i] = float(val)  # type: ignore[arg-type]
                self.values[name] = float(val)  # type: ignore[arg-type]
        return command_written

    @property
    def command(self) -> int:
        return self.in_int[self.offset]

    @property
    def command_writes(self) -> int:
        """How many times the client has written the command register (the script's offset)."""
        return self.in_int_writes[self.offset]

    def int_arg(self, k: int) -> int:
        return self.in_int[self.offset + k]

    def dbl(self, i: int) -> float:
        return self.in_dbl[self.offset + i]

    def dbls(self, start: int, n: int) -> list[float]:
        o = self.offset + start
        return self.in_dbl[o:o + n]

    # ------------------------------------------------------------------ script -> client

    @property
    def state(self) -> int:
        return self.out_int[self.offset]

    def set_state(self, value: int) -> None:
        self._set_int(self.offset, value)

    def set_int_result(self, value: int) -> None:
        self._set_int(self.offset + 1, value)

    def set_dbl_result(self, values: Iterable[float]) -> None:
        for k, x in enumerate(values):
            i = self.offset + k
            self.out_dbl[i] = float(x)
            self.values[f"output_double_register_{i}"] = float(x)

    def start_operation(self) -> None:
        """An async operation starts: the next operation id."""
        self.op_id = (self.op_id + 1) & 127

    def write_progress(self, running: bool, progress: int) -> None:
        self.write_count = (self.write_count + 1) & 127
        word = (progress & 0x7FFF) | (int(running) << 15) | (self.write_count << 16) | (self.op_id << 24)
        self._set_int(self.offset + 2, word)

    def _set_int(self, i: int, value: int) -> None:
        self.out_int[i] = value
        self.values[f"output_int_register_{i}"] = value
