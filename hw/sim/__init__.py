"""The simulated conveyor cell: scenarios (TOML), shapes, a numba ray caster with
ToF effects, and the ``sim://`` camera backend."""
