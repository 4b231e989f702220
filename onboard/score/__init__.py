"""The paper's scoring: the energy model of one control step, the metrics and the books they are
computed from, and the paper-style tables (one row per method)."""
