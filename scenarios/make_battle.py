"""Write scenarios/battle.wad, the Battle task of the paper (4.1, Figure 3 top), and a picture of it.

The map is readable text held here: UDMF (namespace "zdoom") for a seeded maze and a
DECORATE lump for the task's actors. ViZDoom builds the BSP nodes itself and loads
freedoom2.wad as the base game, whose textures and monsters this map uses.

- Maze: an 11x11 grid of 128-unit cells with 32-unit walls (1792 x 1792 units), carved
  by a depth-first search and then opened at random walls, so it has loops and dead ends.
- Random starts: the same maze is stored under MAP01..MAP08, each with its own player
  start cell and heading; the trainer picks one map name per episode.
- Monsters: BattleImp, an Imp that wanders until it sees the player, and after death
  returns at its spawn point (A_Respawn), so kills keep coming.
- Items: BattleItemSpot actors at random cells spawn a counted medkit or clip of ammo
  every few seconds; items vanish after a while so they do not pile up. Picked items
  count in ITEMCOUNT (Table 1's Items), kills in KILLCOUNT (Frag).

    python scenarios/make_battle.py            # writes battle.wad and battle.svg beside itself
"""
import os
import random
import struct

SEED = 2018
CELLS = 11            # cells per side
CELL = 128            # corridor width: four player widths (a player is 32 units wide)
WALL = 32             # wall thickness
EXTRA_OPENINGS = 0.3  # share of the remaining inner walls removed to make loops
N_MAPS = 8            # map names holding the same maze with different starts
N_IMPS = 5
N_ITEM_SPOTS = 20
HEIGHT = 128
LIGHT = 192
WALL_TEXTURE, FLOOR_FLAT, CEILING_FLAT = "STARTAN3", "FLOOR0_1", "CEIL3_5"
PLAYER_START, IMP, ITEM_SPOT = 1, 20001, 20010   # DoomEdNums (the last two defined below)
HERE = os.path.dirname(os.path.abspath(__file__))

DECORATE = """\
// Battle task actors (read by ViZDoom's ZDoom engine; no ACS is used).

// Counted pickups: each one picked adds 1 to ITEMCOUNT. They vanish after 30 s.
actor BattleMedikit : Medikit
{
  +COUNTITEM
  States
  {
  Spawn:
    MEDI A 1050
    Stop
  }
}

actor BattleClip : Clip
{
  +COUNTITEM
  States
  {
  Spawn:
    CLIP A 1050
    Stop
  }
}

// A weaker fireball: 1 to 8 damage instead of the Imp's 3 to 24, so that a fight
// lasts long enough to learn from.
actor BattleBall : DoomImpBall
{
  Damage 1
}

// An Imp that roams the maze until it sees the player, moves at 3/4 of an Imp's
// speed, throws BattleBalls (or claws for 1 to 4), and returns at its spawn point about 3 s after it dies, so the supply
// of monsters never runs out.
actor BattleImp : DoomImp 20001
{
  Speed 6
  States
  {
  Spawn:
    TROO A 0 A_Look
    TROO AABB 3 A_Wander
    TROO A 0 A_Look
    TROO CCDD 3 A_Wander
    Loop
  Melee:
  Missile:
    TROO EF 8 A_FaceTarget
    TROO G 6 A_CustomComboAttack("BattleBall", 32, random(1, 4), "imp/melee")
    Goto See
  Death:
  XDeath:
    TROO I 8
    TROO J 8 A_Scream
    TROO K 6
    TROO L 6 A_NoBlocking
    TROO M 70
  Return:
    TNT1 A 35 A_Respawn
    Loop
  }
}

// An invisible spot that drops a medkit or a clip every 20 s, at a random phase.
actor BattleItemSpot 20010
{
  +NOBLOCKMAP
  +NOGRAVITY
  +NOSECTOR
  States
  {
  Spawn:
    TNT1 A 0
    TNT1 A 0 A_Jump(256, "Wait1", "Wait2", "Wait3", "Wait4")
  Wait1:
    TNT1 A 175
  Wait2:
    TNT1 A 175
  Wait3:
    TNT1 A 175
  Wait4:
    TNT1 A 175
    TNT1 A 0 A_Jump(128, "Ammo")
    TNT1 A 0 A_SpawnItemEx("BattleMedikit")
    Goto Wait1
  Ammo:
    TNT1 A 0 A_SpawnItemEx("BattleClip")
    Goto Wait1
  }
}
"""


def carve_maze(rng):
    """Open cells of a (2n+1)-square block grid: a depth-first maze plus extra openings for loops."""
    size = 2 * CELLS + 1
    open_ = [[False] * size for _ in range(size)]
    stack, seen = [(0, 0)], {(0, 0)}
    open_[1][1] = True
    while stack:
        x, y = stack[-1]
        steps = [(dx, dy) for dx, dy in ((1, 0), (-1, 0), (0, 1), (0, -1))
                 if 0 <= x + dx < CELLS and 0 <= y + dy < CELLS and (x + dx, y + dy) not in seen]
        if not steps:
            stack.pop()
            continue
        dx, dy = rng.choice(steps)
        nx, ny = x + dx, y + dy
        open_[2 * ny + 1][2 * nx + 1] = True
        open_[2 * y + 1 + dy][2 * x + 1 + dx] = True
        seen.add((nx, ny))
        stack.append((nx, ny))
    walls = [(r, c) for r in range(1, size - 1) for c in range(1, size - 1)
             if (r % 2) != (c % 2) and not open_[r][c]]
    for r, c in rng.sample(walls, int(EXTRA_OPENINGS * len(walls))):
        open_[r][c] = True
    return open_


def grid_lines():
    """Map coordinates of the block grid's lines: walls are WALL wide, cells CELL wide."""
    lines, pos = [], 0
    for i in range(2 * CELLS + 2):
        lines.append(pos)
        pos += WALL if i % 2 == 0 else CELL
    return lines


def cell_centre(cell, lines):
    x, y = cell
    return (lines[2 * x + 1] + CELL // 2, lines[2 * y + 1] + CELL // 2)


def udmf(open_, things):
    """TEXTMAP text: one sector per open block, two-sided lines between open blocks, walls elsewhere."""
    size, lines = len(open_), grid_lines()
    vertices, sectors, sides, linedefs = {}, {}, [], []

    def vertex(i, j):
        return vertices.setdefault((i, j), len(vertices))

    for r in range(size):
        for c in range(size):
            if open_[r][c]:
                sectors[(r, c)] = len(sectors)
    for (r, c), sector in sectors.items():
        # Clockwise around the block, so the block lies on each line's right (front) side.
        corners = [(c, r), (c, r + 1), (c + 1, r + 1), (c + 1, r), (c, r)]
        neighbours = [(r, c - 1), (r + 1, c), (r, c + 1), (r - 1, c)]
        for (a, b), nb in zip(zip(corners, corners[1:]), neighbours):
            if nb in sectors:
                if nb < (r, c):
                    continue                       # written once, from the other block
                sides.append(f'sidedef {{ sector = {sector}; }}')
                sides.append(f'sidedef {{ sector = {sectors[nb]}; }}')
                linedefs.append(f'linedef {{ v1 = {vertex(*a)}; v2 = {vertex(*b)}; sidefront = {len(sides) - 2}; '
                                f'sideback = {len(sides) - 1}; twosided = true; }}')
            else:
                sides.append(f'sidedef {{ sector = {sector}; texturemiddle = "{WALL_TEXTURE}"; }}')
                linedefs.append(f'linedef {{ v1 = {vertex(*a)}; v2 = {vertex(*b)}; sidefront = {len(sides) - 1}; '
                                f'blocking = true; }}')
    out = ['namespace = "zdoom";']
    for kind, x, y, angle in things:
        out.append(f'thing {{ x = {x}.0; y = {y}.0; angle = {angle}; type = {kind}; skill1 = true; skill2 = true; '
                   f'skill3 = true; skill4 = true; skill5 = true; single = true; }}')
    for (i, j) in sorted(vertices, key=vertices.get):
        out.append(f'vertex {{ x = {lines[i]}.0; y = {lines[j]}.0; }}')
    out += linedefs + sides
    for _ in sectors:
        out.append(f'sector {{ heightfloor = 0; heightceiling = {HEIGHT}; texturefloor = "{FLOOR_FLAT}"; '
                   f'textureceiling = "{CEILING_FLAT}"; lightlevel = {LIGHT}; }}')
    return "\n".join(out) + "\n"


def layout(seed=SEED):
    """The maze and every thing's place, all drawn from one seeded generator."""
    rng = random.Random(seed)
    open_ = carve_maze(rng)
    lines = grid_lines()
    cells = [(x, y) for x in range(CELLS) for y in range(CELLS)]
    picked = rng.sample(cells, N_MAPS + N_IMPS + N_ITEM_SPOTS)
    starts = [(*cell_centre(c, lines), rng.randrange(0, 360, 15)) for c in picked[:N_MAPS]]
    imps = [(IMP, *cell_centre(c, lines), rng.randrange(0, 360, 45)) for c in picked[N_MAPS:N_MAPS + N_IMPS]]
    spots = [(ITEM_SPOT, *cell_centre(c, lines), 0) for c in picked[N_MAPS + N_IMPS:]]
    return open_, starts, imps, spots


def wad(lumps):
    """A PWAD from (name, bytes) pairs."""
    body, directory, offset = b"", b"", 12
    for name, data in lumps:
        directory += struct.pack("<ii8s", offset, len(data), name.encode())
        body += data
        offset += len(data)
    return b"PWAD" + struct.pack("<ii", len(lumps), offset) + body + directory


def svg(open_, starts, imps, spots):
    """A top-down picture: walls dark, player starts as arrows' dots, Imps red, item spots green."""
    lines, size = grid_lines(), len(open_)
    total = lines[-1]
    out = [f'<svg xmlns="http://www.w3.org/2000/svg" width="600" height="600" viewBox="0 0 {total} {total}">',
           f'<rect width="{total}" height="{total}" fill="#333"/>']
    for r in range(size):
        for c in range(size):
            if open_[r][c]:
                x, y = lines[c], lines[r]
                w, h = lines[c + 1] - x, lines[r + 1] - y
                out.append(f'<rect x="{x}" y="{total - y - h}" width="{w}" height="{h}" fill="#ddd"/>')
    for x, y, _ in starts:
        out.append(f'<circle cx="{x}" cy="{total - y}" r="22" fill="#2a6fdb"/>')
    for _, x, y, _ in imps:
        out.append(f'<circle cx="{x}" cy="{total - y}" r="22" fill="#d33"/>')
    for _, x, y, _ in spots:
        out.append(f'<rect x="{x - 14}" y="{total - y - 14}" width="28" height="28" fill="#2a2"/>')
    out.append("</svg>")
    return "\n".join(out) + "\n"


def build(seed=SEED):
    """The WAD's bytes and the SVG's text for a seed."""
    open_, starts, imps, spots = layout(seed)
    lumps = [("DECORATE", DECORATE.encode())]
    for i, start in enumerate(starts):
        textmap = udmf(open_, [(PLAYER_START, *start)] + imps + spots)
        lumps += [(f"MAP{i + 1:02d}", b""), ("TEXTMAP", textmap.encode()), ("ENDMAP", b"")]
    return wad(lumps), svg(open_, starts, imps, spots)


if __name__ == "__main__":
    data, picture = build()
    with open(os.path.join(HERE, "battle.wad"), "wb") as f:
        f.write(data)
    with open(os.path.join(HERE, "battle.svg"), "w") as f:
        f.write(picture)
    print(f"wrote scenarios/battle.wad ({len(data)} bytes, {N_MAPS} maps) and scenarios/battle.svg")
