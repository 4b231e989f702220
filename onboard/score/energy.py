"""The paper's energy model: what one control step costs, from its decision and the bytes sent.

PAPER.md: E_local = 0.15 J (the local head runs every step), E_cloud = 1.5 J for compute plus the
transmission of the paper's 24x24 embedding, 6.94e-5 J per transmitted byte. A cloud step costs
E_local + E_cloud, corrected by the per-byte cost of whatever differs from the reference payload,
so a raw image costs more to send than an embedding while the paper's constants stay exact.

Beyond the paper, so that energy is physical: ``idle_W`` is the power the car's computer draws
while it sits waiting for a cloud reply (a Jetson does not switch off while its radio waits);
``wait_J(s)`` books it. The default, 3 W, is the paper's own figure read as a power: E_local =
0.15 J per 50 ms control step. A calibrated car profile measures it (``calib energy``). With
no network delay nothing changes; under the paper's 0.5 s latency a cloud decision costs about
1.5 J more, which is what a waiting car pays.
"""

from __future__ import annotations

from dataclasses import dataclass

EMBEDDING_BYTES_FP16 = 24 * 24 * 2


@dataclass(frozen=True)
class EnergyModel:
    local_J: float = 0.15
    cloud_J: float = 1.5
    per_byte_J: float = 6.94e-5
    reference_bytes: int = EMBEDDING_BYTES_FP16
    idle_W: float = 3.0

    def __post_init__(self) -> None:
        if min(self.local_J, self.cloud_J, self.per_byte_J, self.idle_W) < 0 or \
                self.reference_bytes < 0:
            raise ValueError(f"energy constants must be >= 0, got {self}")

    def wait_J(self, wait_s: float) -> float:
        """Energy drawn while waiting ``wait_s`` for a reply (idle power x time)."""
        return self.idle_W * max(wait_s, 0.0)

    def step_J(self, cloud: bool, bytes_sent: int = 0) -> float:
        """Energy of one control step; ``bytes_sent`` only matters for a cloud step."""
        if not cloud:
            return self.local_J
        extra = self.per_byte_J * (bytes_sent - self.reference_bytes)
        return self.local_J + max(self.cloud_J + extra, 0.0)

    def max_step_J(self, payload_bytes: int = EMBEDDING_BYTES_FP16) -> float:
        """m_e: the most one step can cost with this payload (a cloud step)."""
        return max(self.step_J(True, payload_bytes), self.local_J)
