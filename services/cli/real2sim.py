"""``ag real2sim FILE``: check a Real2Sim scene file and print the world pose of every body it imports.

    ag real2sim configs/scenes/sponge_stacking_real2sim.toml

The file (format: ``configs/scenes/README.md``) is read and checked exactly as the twin imports it
(``services.twin.real2sim.Real2SimImporter``): a bad file is one line naming the object and the field (exit 2).
"""

from __future__ import annotations

import math

from services.cli.common import EXIT_OK, run, tool_parser
from services.twin.real2sim import Real2SimImporter
from shared.geometry import yaw_of


def main(argv: list[str], prog: str = "ag real2sim") -> int:
    parser = tool_parser(prog, __doc__)
    parser.add_argument("file", help="a Real2Sim scene file")
    args = parser.parse_args(argv)

    def body() -> int:
        imported = Real2SimImporter().load(args.file)
        print(f"{args.file}: task {imported.task.name}, {len(imported.scene.bodies)} bodies")
        for spec in imported.scene.bodies:
            x, y, z = spec.pose.position
            yaw = math.degrees(yaw_of(spec.pose.orientation))
            print(f"  {spec.name:<20} {spec.shape:<9} at ({x:+.4f}, {y:+.4f}, {z:+.4f}) yaw {yaw:+.1f} deg")
        return EXIT_OK

    return run(prog, body)
