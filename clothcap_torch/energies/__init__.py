"""Energy terms of the paper as small pure torch functions (one value per call).

Units, one convention for every module: inputs are tensors in metres; every term returns a
dimensionless value or a value in m^2, and a stage's weight that the paper gives per mm^2 is
converted by :data:`MM2` where the stage composes its energy. The modules differ in how they
reduce over elements, as their sections of the paper do:

- :mod:`.terms` (5.1, Eq. 3-10): means over points, edges or vertices, all dimensionless (the
  robust data terms by construction; the coupling and the Laplacian divide squared lengths by
  the squared rest edge lengths).
- :mod:`.cloth` (5.3, Eq. 15-21): sums over elements, as in the paper (m^2 or dimensionless);
  the multi-cloth aligner scales them by ``MM2`` and normalises the total by its data count.
- :mod:`.shape` (5.4): means of squared lengths, returned in mm^2 (``MM2 *`` m^2), so that the
  retargeting weights do not depend on the mesh resolution.
"""

#: (1000 mm / m)^2: converts squared lengths in m^2 to mm^2, the unit the paper's weights of
#: squared lengths assume.
MM2 = 1e6

__all__ = ["MM2"]
