"""``insert_touch``: the insertion with more clearance (2.5 mm per side) and a deeper chamfer
(10 mm), so that moderate misalignment can be felt and corrected, and with what only touch
reveals randomised per episode: the block's height (±8 mm, about 1 px at 64 px). The scripted base
policy carries a lateral bias of up to 16 mm; up to about 8 mm they slide in along the chamfer, large ones
land on the rim and jam.
"""

from __future__ import annotations

from tacodata.sim.tasks.insert import Insert, block_xml

HEIGHT_RANGE = (-0.008, 0.008)      # m, block offset from nominal
P_HEIGHT = 5                        # plan-parameter slot


class InsertTouch(Insert):
    name = "insert_touch"
    instruction = "pick up the green peg and insert it into the square hole, whatever its height"
    hole_half, chamfer = 0.0145, 0.010
    max_bias = 0.016

    def objects_xml(self) -> str:
        p = self.peg_half
        xml = block_xml(self.hole_half, self.hole_top, self.chamfer, bottom=-0.015)
        return xml + f"""
<body name="peg" pos="0.5 -0.12 {p[2] + 0.001}">
  <freejoint name="peg"/>
  <geom name="peg" type="box" size="{p[0]} {p[1]} {p[2]}" mass="0.1"
        rgba="0.2 0.55 0.25 1" friction="1.0 0.01 0.001"/>
</body>"""

    def place(self, env, rng, params) -> None:
        super().place(env, rng, params)          # the same object positions as insert's seed
        params[P_HEIGHT] = rng.uniform(*HEIGHT_RANGE)
        env.model.body_pos[env.handles["hole_body"]][2] = params[P_HEIGHT]

    def sync_model(self, env) -> None:
        from tacodata.sim.env import U_PARAMS

        super().sync_model(env)
        env.model.body_pos[env.handles["hole_body"]][2] = env.ud[U_PARAMS][P_HEIGHT]

    def block_z(self, params) -> float:
        return float(params[P_HEIGHT])
