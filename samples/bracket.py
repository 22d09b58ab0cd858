"""An L-bracket with a mounting hole and a filleted inner corner, modelled in build123d (mm).

distmap runs this file in a child interpreter and converts the part that ``build()``
returns (see "Parametric CAD: build123d scripts" in the README)::

    distmap convert samples/bracket.py -o bracket.vdb --voxel-size 0.5mm

Change the parameters below and convert again: the script is the model.
"""

from build123d import Align, Axis, Box, BuildPart, Cylinder, Locations, Mode, fillet

LENGTH = 40.0  # base plate along x
WIDTH = 30.0  # along y
HEIGHT = 30.0  # upright along z
THICK = 5.0  # plate and upright thickness
HOLE = 4.0  # mounting hole radius
RADIUS = 4.0  # inner corner fillet

MIN = (Align.MIN, Align.MIN, Align.MIN)


def build():
    """The bracket as a build123d ``Part``: plate on z = 0, upright at x = 0."""
    with BuildPart() as bracket:
        Box(LENGTH, WIDTH, THICK, align=MIN)
        Box(THICK, WIDTH, HEIGHT, align=MIN)
        # The inner corner: the edge along y where the plate's top meets the upright's face.
        corner = bracket.edges().filter_by(Axis.Y).filter_by_position(Axis.X, THICK - 1e-6, THICK + 1e-6)
        fillet(corner.filter_by_position(Axis.Z, THICK - 1e-6, THICK + 1e-6), radius=RADIUS)
        with Locations((LENGTH - 12.0, WIDTH / 2, 0.0)):
            Cylinder(HOLE, THICK, align=(Align.CENTER, Align.CENTER, Align.MIN), mode=Mode.SUBTRACT)
    return bracket.part


if __name__ == "__main__":  # a viewer block: skipped when distmap runs the script
    print(build().volume)
