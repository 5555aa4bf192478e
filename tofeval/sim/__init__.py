"""The forward model: scene + camera + light + sensor + effects -> raw 4-phase frames in DN.

Owns the scene geometry and its ground truth (``scene``: planes and meshes ray cast with Open3D;
``scenes_multipath`` and ``scenes_fusion``: ready-made scenes for the studies), the light sources
(``light``: flood radiometry and the DOE spot lattice), the frame's intermediate quantities
(``forward``: returns, phasors, taps and the context every effect reads), the two-tap pixel and
ADC (``sensor``), automatic exposure (``exposure``), the compiled tap kernel (``kernel``) and the
simulator that chains them (``simulate``). May import the root modules and ``tofeval.effects``
(only ``simulate`` does; the effects in turn read ``forward``, ``scene`` and ``light``).
"""
