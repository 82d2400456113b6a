"""Three-point bending of a bonded-particle wheat stalk.

Modules, one concern each: `experiment` (the plug-in), `model` (the run's set-up), `stalk` (particle
tube and its bonds), `datafile` (LIGGGHTS data file), `bond_stiffness` (per-unit-area bond stiffness
-> harmonic spring constants), `beam` (beam theory and the equivalent beam of the discrete stalk),
`force_curve` (force-deflection post-processing), `rig` (support and indenter meshes), `plots`.
The stiffness calibration is a stage of `demcal.calibration.stage` (its bracket step).
"""
