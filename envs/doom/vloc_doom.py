#!/usr/bin/env python3
"""vloc Freedoom/ViZDoom sidecar.

Two roles (see envs/doom/README.md for the exact formats):
  export  WAD + map + cell size + seed -> an export directory (format vloc-doom-export/1)
  serve   a live bridge over stdin/stdout, one JSON object per line

Conventions: 1 m = 32 map units; x, y = map x, y / 32; z = floor under the feet / 32;
yaw = Doom ANGLE in degrees (CCW from +x, 0 = east, 90 = north), the same as ROS yaw.
The Rust side (src/env/doom.rs) embeds this file and runs it with the repo's .venv python.
"""

import argparse
import base64
import collections
import hashlib
import io
import json
import math
import os
import shutil
import signal
import struct
import sys
import tempfile
import time

import numpy as np
from PIL import Image

try:
    import vizdoom as vzd
except ImportError as e:  # the Rust side turns this line into a set-up hint
    sys.stderr.write(f"vloc_doom: cannot import vizdoom ({e}); run ./setup.sh\n")
    sys.exit(3)

FORMAT = "vloc-doom-export/1"
SERVE_PROTOCOL = "vloc-doom-serve/1"
UNITS_PER_M = 32.0
PLAYER_RADIUS = 16.0
PLAYER_HEIGHT = 56.0
MAX_STEP_UP = 24.0
VIEW_HEIGHT = 41.0
# Grid centres are offset from Doom's 16/32/64-unit lattice so they never sit exactly on a wall.
LATTICE_OFFSET_UNITS = 5
IMAGE_SIZE = 224
# After a drop the frictionless airborne slide may carry the player this many cells at most.
MAX_DROP_CELLS = 4
JPEG_QUALITY = 90
# ViZDoom's depth buffer (1.3.2, software renderer) is 8-bit: planar depth along the optical axis
# (a fronto-parallel wall reads the same in every column), linear in distance. Measured on MAP01
# (a flat wall at 48..400 map units, 22 positions, max residual 0.41 levels):
#   level = 0.14081 * z_units - 1.411, i.e. one level = 7.10 units = 0.222 m; 255 = saturated.
# The export converts levels to millimetres (16-bit PNG) so readers need no engine constants.
DEPTH_LEVEL_PER_UNIT = 0.14081
DEPTH_LEVEL_OFFSET = -1.411
DEPTH_SATURATED = 255
MAP_LUMPS = ["THINGS", "LINEDEFS", "SIDEDEFS", "VERTEXES", "SEGS", "SSECTORS", "NODES", "SECTORS",
             "REJECT", "BLOCKMAP"]
# Doom door specials: manual ones act on the line's back sector, the others on tagged sectors.
DOOR_MANUAL = {1, 26, 27, 28, 31, 32, 33, 34, 117, 118}
DOOR_TAGGED = {2, 3, 4, 16, 29, 42, 46, 50, 61, 63, 75, 76, 86, 90, 99, 103, 105, 106, 107, 108,
               109, 110, 111, 112, 113, 114, 115, 116, 133, 134, 135, 136, 137}
ML_BLOCKING = 0x0001
NO_SIDE = 0xFFFF
# heading k -> unit direction (k * 90 deg)
HEADING_DIRS = [(1, 0), (0, 1), (-1, 0), (0, -1)]


class SidecarError(Exception):
    pass


def log(msg):
    sys.stderr.write(f"vloc_doom: {msg}\n")
    sys.stderr.flush()


class Progress:
    """Machine-readable progress lines on stderr: `progress STAGE DONE TOTAL` (throttled)."""

    def __init__(self, stage, total):
        self.stage, self.total, self.last = stage, total, 0.0
        self.update(0, force=True)

    def update(self, done, force=False, total=None):
        if total is not None:
            self.total = total
        now = time.monotonic()
        if force or now - self.last >= 0.5:
            self.last = now
            sys.stderr.write(f"progress {self.stage} {done} {self.total}\n")
            sys.stderr.flush()

    def finish(self, done):
        self.update(done, force=True, total=done if self.total < done else None)


# ----------------------------------------------------------------------------------------------
# WAD reading, map geometry and the static (doors open, specials cleared) copy
# ----------------------------------------------------------------------------------------------

def resolve_wad(wad):
    if os.path.isfile(wad):
        return os.path.abspath(wad)
    bundled = os.path.join(os.path.dirname(vzd.__file__), wad if wad.endswith(".wad") else wad + ".wad")
    if os.path.isfile(bundled):
        return bundled
    raise SidecarError(f"WAD '{wad}' not found: expected a file path or a WAD bundled with vizdoom "
                       f"(freedoom1, freedoom2)")


def read_map_lumps(wad_path, map_name):
    data = open(wad_path, "rb").read()
    ident, n, off = struct.unpack("<4sii", data[:12])
    if ident not in (b"IWAD", b"PWAD"):
        raise SidecarError(f"{wad_path}: not a WAD file (magic {ident!r})")
    entries = []
    for i in range(n):
        lo, ls, nm = struct.unpack("<ii8s", data[off + 16 * i: off + 16 * i + 16])
        entries.append((nm.rstrip(b"\0").decode("ascii", "replace").upper(), data[lo:lo + ls]))
    want = map_name.upper()
    for i, (nm, _) in enumerate(entries):
        if nm == want:
            lumps = {}
            for nm2, payload in entries[i + 1:]:
                if nm2 in MAP_LUMPS or nm2 == "BEHAVIOR":
                    lumps[nm2] = payload
                else:
                    break
            if "BEHAVIOR" in lumps:
                raise SidecarError(f"{wad_path} {want}: Hexen-format maps are not supported")
            missing = [k for k in ("THINGS", "LINEDEFS", "SIDEDEFS", "VERTEXES", "SECTORS") if k not in lumps]
            if missing:
                raise SidecarError(f"{wad_path} {want}: map lumps missing: {missing}")
            return lumps
    maps = [nm for nm, _ in entries if len(nm) == 5 and nm.startswith("MAP") or
            (len(nm) == 4 and nm[0] == "E" and nm[2] == "M")]
    raise SidecarError(f"{wad_path}: no map '{want}' (maps: {', '.join(maps[:40])})")


LINEDEF_T = np.dtype([("v1", "<u2"), ("v2", "<u2"), ("flags", "<u2"), ("special", "<u2"),
                      ("tag", "<u2"), ("right", "<u2"), ("left", "<u2")])
SIDEDEF_T = np.dtype([("xoff", "<i2"), ("yoff", "<i2"), ("upper", "S8"), ("lower", "S8"),
                      ("mid", "S8"), ("sector", "<u2")])
SECTOR_T = np.dtype([("floor", "<i2"), ("ceil", "<i2"), ("ftex", "S8"), ("ctex", "S8"),
                     ("light", "<i2"), ("special", "<u2"), ("tag", "<u2")])
THING_T = np.dtype([("x", "<i2"), ("y", "<i2"), ("angle", "<i2"), ("type", "<u2"), ("flags", "<u2")])


def static_copy(lumps):
    """Doors opened (ceiling raised to the lowest neighbouring ceiling - 4, as an opened Doom door),
    every line and sector special and tag cleared (no triggers, lifts, teleports, flicker, scrolls).
    Returns new lumps and the number of doors opened."""
    lines = np.frombuffer(lumps["LINEDEFS"], LINEDEF_T).copy()
    sides = np.frombuffer(lumps["SIDEDEFS"], SIDEDEF_T)
    sectors = np.frombuffer(lumps["SECTORS"], SECTOR_T).copy()
    doors = set()
    for ln in lines:
        sp = int(ln["special"])
        if sp in DOOR_MANUAL and ln["left"] != NO_SIDE:
            doors.add(int(sides[ln["left"]]["sector"]))
        elif sp in DOOR_TAGGED and ln["tag"] != 0:
            doors.update(np.nonzero(sectors["tag"] == ln["tag"])[0].tolist())
    neighbours = collections.defaultdict(set)
    for ln in lines:
        if ln["right"] != NO_SIDE and ln["left"] != NO_SIDE:
            a, b = int(sides[ln["right"]]["sector"]), int(sides[ln["left"]]["sector"])
            if a != b:
                neighbours[a].add(b)
                neighbours[b].add(a)
    opened = 0
    for s in sorted(doors):
        if not neighbours[s]:
            continue
        target = min(int(sectors[n]["ceil"]) for n in neighbours[s]) - 4
        if target > sectors[s]["ceil"]:
            sectors[s]["ceil"] = target
            opened += 1
    lines["special"] = 0
    lines["tag"] = 0
    sectors["special"] = 0
    sectors["tag"] = 0
    out = dict(lumps)
    out["LINEDEFS"] = lines.tobytes()
    out["SECTORS"] = sectors.tobytes()
    return out, opened


def write_pwad(path, map_name, lumps):
    order = [(map_name.upper(), b"")] + [(k, lumps[k]) for k in MAP_LUMPS if k in lumps]
    body = bytearray()
    directory = bytearray()
    pos = 12
    for name, payload in order:
        directory += struct.pack("<ii8s", pos, len(payload), name.encode("ascii"))
        body += payload
        pos += len(payload)
    with open(path, "wb") as f:
        f.write(struct.pack("<4sii", b"PWAD", len(order), 12 + len(body)))
        f.write(body)
        f.write(directory)


class MapGeom:
    """Map geometry in map units, for point-in-sector and player-box clearance tests."""

    def __init__(self, lumps):
        v = np.frombuffer(lumps["VERTEXES"], "<i2").reshape(-1, 2).astype(np.float64)
        lines = np.frombuffer(lumps["LINEDEFS"], LINEDEF_T)
        sides = np.frombuffer(lumps["SIDEDEFS"], SIDEDEF_T)
        sec = np.frombuffer(lumps["SECTORS"], SECTOR_T)
        things = np.frombuffer(lumps["THINGS"], THING_T)
        self.floor = sec["floor"].astype(np.float64)
        self.ceil = sec["ceil"].astype(np.float64)
        self.a = v[lines["v1"]]
        self.b = v[lines["v2"]]
        side_sector = sides["sector"].astype(np.int64)
        self.front = np.where(lines["right"] != NO_SIDE, side_sector[np.minimum(lines["right"], len(sides) - 1)], -1)
        self.back = np.where(lines["left"] != NO_SIDE, side_sector[np.minimum(lines["left"], len(sides) - 1)], -1)
        self.bounds = (v[:, 0].min(), v[:, 1].min(), v[:, 0].max(), v[:, 1].max())
        two = self.back >= 0
        fs, bs = np.maximum(self.front, 0), np.maximum(self.back, 0)
        hi_floor = np.maximum(self.floor[fs], self.floor[bs])
        lo_ceil = np.minimum(self.ceil[fs], self.ceil[bs])
        # Lines the player's box may not straddle at rest (a drop-off edge may be straddled; the
        # engine decides whether it can be crossed).
        self.blocking = (~two) | ((lines["flags"] & ML_BLOCKING) != 0) | (lo_ceil - hi_floor < PLAYER_HEIGHT)
        self.ba = self.a[self.blocking]
        self.bb = self.b[self.blocking]
        starts = things[things["type"] == 1]
        if len(starts) == 0:
            raise SidecarError("the map has no player 1 start")
        self.start = (float(starts[0]["x"]), float(starts[0]["y"]), float(starts[0]["angle"]))

    def sector_at(self, px, py):
        """Sector index of each point (-1 = void): the nearest line hit by a ray towards +x, and
        the side of it facing the point. BSP leaves tile the void too, so this is not BSP-based."""
        px, py = np.asarray(px, np.float64), np.asarray(py, np.float64)
        out = np.full(px.shape, -1, np.int64)
        ax, ay, bx, by = self.a[:, 0], self.a[:, 1], self.b[:, 0], self.b[:, 1]
        for s in range(0, len(px), 256):
            x = px[s:s + 256, None]
            y = py[s:s + 256, None]
            spans = (ay <= y) != (by <= y)
            dy = np.where(by - ay == 0, 1.0, by - ay)
            xi = ax + (y - ay) * (bx - ax) / dy
            hit = spans & (xi > x)
            dist = np.where(hit, xi - x, np.inf)
            k = np.argmin(dist, axis=1)
            ok = np.isfinite(dist[np.arange(len(k)), k])
            cross = (bx[k] - ax[k]) * (y[:, 0] - ay[k]) - (by[k] - ay[k]) * (x[:, 0] - ax[k])
            sect = np.where(cross < 0, self.front[k], self.back[k])
            out[s:s + 256] = np.where(ok, sect, -1)
        return out

    def box_clear(self, px, py, half=PLAYER_RADIUS + 0.5):
        """True where the player's square box at (px, py) touches no blocking line (separating axes)."""
        px, py = np.asarray(px, np.float64), np.asarray(py, np.float64)
        out = np.ones(px.shape, bool)
        ax, ay, bx, by = self.ba[:, 0], self.ba[:, 1], self.bb[:, 0], self.bb[:, 1]
        nx, ny = -(by - ay), bx - ax
        lo_x, hi_x = np.minimum(ax, bx), np.maximum(ax, bx)
        lo_y, hi_y = np.minimum(ay, by), np.maximum(ay, by)
        for s in range(0, len(px), 256):
            x = px[s:s + 256, None]
            y = py[s:s + 256, None]
            overlap = (lo_x <= x + half) & (hi_x >= x - half) & (lo_y <= y + half) & (hi_y >= y - half)
            sep = np.abs(nx * (x - ax) + ny * (y - ay)) > half * (np.abs(nx) + np.abs(ny))
            out[s:s + 256] = ~np.any(overlap & ~sep, axis=1)
        return out

    def stand_z(self, x, y):
        """Floor height the player stands on at (x, y): the highest floor under its box (Doom)."""
        r = PLAYER_RADIUS - 0.1
        xs = np.array([x - r, x, x + r] * 3, np.float64)
        ys = np.repeat(np.array([y - r, y, y + r], np.float64), 3)
        sect = self.sector_at(xs, ys)
        return float(self.floor[sect[sect >= 0]].max())

    def standable(self, px, py):
        """Points where the player can stand: inside a sector with headroom and a clear box."""
        px, py = np.atleast_1d(np.asarray(px, np.float64)), np.atleast_1d(np.asarray(py, np.float64))
        sect = self.sector_at(px, py)
        ok = sect >= 0
        s = np.maximum(sect, 0)
        ok &= (self.ceil[s] - self.floor[s]) >= PLAYER_HEIGHT
        idx = np.nonzero(ok)[0]
        if len(idx):
            ok[idx] = self.box_clear(px[idx], py[idx])
        return ok


# ----------------------------------------------------------------------------------------------
# The engine
# ----------------------------------------------------------------------------------------------

GV = vzd.GameVariable


def wrap_deg(a):
    a = math.fmod(a, 360.0)
    if a <= -180.0:
        a += 360.0
    elif a > 180.0:
        a -= 360.0
    return a


def landing_steps(mx, my, dx, dy, step_u, tol, dropped):
    """How many cells along (dx, dy) a move of (mx, my) units landed: 1 when the rest point lies
    within tol (Chebyshev) of the neighbour centre; m <= MAX_DROP_CELLS when the floor dropped and
    the airborne, frictionless slide carried the player on to within tol of the m-th centre along
    the heading (stairs down, ledges); None otherwise (blocked, slid sideways, between centres)."""
    along = mx * dx + my * dy
    lateral = abs(-mx * dy + my * dx)
    if lateral > tol:
        return None
    for m in (range(1, MAX_DROP_CELLS + 1) if dropped else (1,)):
        if abs(along - m * step_u) <= tol:
            return m
    return None


def tics_for(units):
    """Tics of MOVE_FORWARD whose rest displacement (8.33 k - 0.55 units, measured) is nearest."""
    return max(1, int(round((units + 0.55) / 8.33)))


class Engine:
    """One ViZDoom game: pose setting, one-step probes, settled renders."""

    def __init__(self, iwad, pwad, map_name, monsters, seed):
        g = vzd.DoomGame()
        g.set_doom_game_path(iwad)
        if pwad:
            g.set_doom_scenario_path(pwad)
        g.set_doom_map(map_name)
        g.set_screen_resolution(vzd.ScreenResolution.RES_320X240)
        g.set_screen_format(vzd.ScreenFormat.RGB24)
        # Depth for the localization database (pose refinement warps database images with it).
        g.set_depth_buffer_enabled(True)
        for setter in ("set_render_hud", "set_render_minimal_hud", "set_render_weapon",
                       "set_render_crosshair", "set_render_messages", "set_render_screen_flashes",
                       "set_render_particles", "set_render_effects_sprites", "set_render_decals",
                       "set_render_corpses"):
            getattr(g, setter)(False)
        g.set_available_buttons([vzd.Button.MOVE_FORWARD, vzd.Button.MOVE_BACKWARD,
                                 vzd.Button.TURN_LEFT_RIGHT_DELTA])
        g.set_available_game_variables([GV.POSITION_X, GV.POSITION_Y, GV.POSITION_Z, GV.ANGLE,
                                        GV.VELOCITY_X, GV.VELOCITY_Y, GV.VELOCITY_Z, GV.VIEW_HEIGHT])
        args = "+sv_cheats 1 +movebob 0 +freelook 0"
        if not monsters:
            args += " -nomonsters"
        g.add_game_args(args)
        g.set_window_visible(False)
        g.set_sound_enabled(False)
        g.set_mode(vzd.Mode.PLAYER)
        g.set_episode_timeout(0)
        g.set_seed(seed)
        # ViZDoom writes its config (_vizdoom.ini) to the working directory unless told otherwise.
        self.cfgdir = tempfile.mkdtemp(prefix="vloc-vizdoom-")
        g.set_doom_config_path(os.path.join(self.cfgdir, "_vizdoom.ini"))
        g.init()
        self.g = g
        self.seed = seed
        self.new_episode()

    def new_episode(self):
        # The seed again before every episode: ViZDoom otherwise draws each episode's seed from
        # the previous one, and the level's random effects (flickering lights) with it.
        self.g.set_seed(self.seed)
        self.g.new_episode()
        self.g.send_game_command("god")
        # Turn input is ignored for the first ~7 tics of an episode.
        self.g.set_action([0, 0, 0])
        self.g.advance_action(10, True)

    def _check(self):
        if self.g.is_episode_finished():
            self.new_episode()

    def var(self, v):
        return self.g.get_game_variable(v)

    def pose_units(self):
        g = self.g
        return (g.get_game_variable(GV.POSITION_X), g.get_game_variable(GV.POSITION_Y),
                g.get_game_variable(GV.POSITION_Z), g.get_game_variable(GV.ANGLE))

    def at_rest(self):
        g = self.g
        return (g.get_game_variable(GV.VELOCITY_X) == 0 and g.get_game_variable(GV.VELOCITY_Y) == 0
                and g.get_game_variable(GV.VELOCITY_Z) == 0)

    def settle(self, first=30, limit=240):
        """Idle until the player is at rest (friction takes 26-46 tics) and the view height is back.
        Tics without a state update cost ~0.01 ms, with one ~0.35 ms: check every 4 tics only."""
        g = self.g
        g.set_action([0, 0, 0])
        n = 0
        step = first
        while n < limit:
            if step:
                g.advance_action(step, True)
                n += step
            self._check()
            if self.at_rest() and abs(g.get_game_variable(GV.VIEW_HEIGHT) - VIEW_HEIGHT) < 0.01:
                return True
            step = 4
        return False

    def teleport(self, xu, yu, yaw_deg, wait_view=True):
        """Warp to integer map units (the player must be at rest: warp keeps momentum) and set the
        yaw exactly with a turn delta in the same tic."""
        self._check()
        g = self.g
        if not self.at_rest():
            self.settle(first=0)
        g.send_game_command(f"warp {int(xu)} {int(yu)}")
        delta = wrap_deg(g.get_game_variable(GV.ANGLE) - yaw_deg)
        g.set_action([0, 0, delta])
        g.advance_action(1, True)
        g.set_action([0, 0, 0])
        if wait_view:
            # After a warp onto a lower floor the view height dips for ~2 tics.
            for _ in range(30):
                if abs(g.get_game_variable(GV.VIEW_HEIGHT) - VIEW_HEIGHT) < 0.01 and self.at_rest():
                    break
                g.advance_action(1, True)
        return self.pose_units()

    def turn_to(self, yaw_deg):
        g = self.g
        delta = wrap_deg(g.get_game_variable(GV.ANGLE) - yaw_deg)
        g.set_action([0, 0, delta])
        g.advance_action(1, True)
        g.set_action([0, 0, 0])

    def press(self, backward, tics):
        g = self.g
        g.set_action([0, 1, 0] if backward else [1, 0, 0])
        g.advance_action(tics, False)
        g.set_action([0, 0, 0])
        self.settle()
        return self.pose_units()

    def _state(self):
        st = self.g.get_state()
        if st is None:
            self.new_episode()
            st = self.g.get_state()
        return st

    def image(self):
        buf = self._state().screen_buffer  # H x W x 3
        h, w = buf.shape[:2]
        s = min(h, w)
        y0, x0 = (h - s) // 2, (w - s) // 2
        img = Image.fromarray(np.ascontiguousarray(buf[y0:y0 + s, x0:x0 + s]))
        return img.resize((IMAGE_SIZE, IMAGE_SIZE), Image.Resampling.BILINEAR)

    def depth_mm(self):
        """The depth of the current view, cropped and resized as image() (nearest neighbour: no
        blending across depth edges), in millimetres along the optical axis; 0 = unknown
        (saturated level: farther than ~56 m, or sky)."""
        d = self._state().depth_buffer  # H x W uint8
        h, w = d.shape
        s = min(h, w)
        y0, x0 = (h - s) // 2, (w - s) // 2
        idx = np.minimum(((np.arange(IMAGE_SIZE) + 0.5) * s / IMAGE_SIZE).astype(np.int64), s - 1)
        lv = d[y0:y0 + s, x0:x0 + s][np.ix_(idx, idx)].astype(np.float64)
        mm = (lv - DEPTH_LEVEL_OFFSET) / DEPTH_LEVEL_PER_UNIT / UNITS_PER_M * 1000.0
        mm[lv >= DEPTH_SATURATED] = 0
        return np.round(mm).astype(np.uint16)

    def close(self):
        self.g.close()
        shutil.rmtree(self.cfgdir, ignore_errors=True)


# ----------------------------------------------------------------------------------------------
# probing on several engines
# ----------------------------------------------------------------------------------------------

def probe_cells(eng, cmd, points, tics):
    """The engine readings behind exploration, for a list of cell centres (map units):
    `valid`: z after a warp to each; `probe`: for each, 8 tuples (z at rest after the warp, x, y, z
    after the press) for heading 0..3 x (forward, backward)."""
    out = []
    for x, y in points:
        if cmd == "valid":
            eng.teleport(x, y, 0.0, wait_view=False)
            out.append(eng.var(GV.POSITION_Z))
        else:
            cell = []
            for h in range(4):
                for backward in (False, True):
                    eng.teleport(x, y, 90.0 * h, wait_view=False)
                    z0 = eng.var(GV.POSITION_Z)
                    px, py, pz, _ = eng.press(backward, tics)
                    cell.append((z0, px, py, pz))
            out.append(cell)
    return out


# Renders per fresh episode. Every chunk of renders starts with a new episode (a level reload,
# ~45 ms), so what a render shows (animated flats, flickering lights, pickups already walked over)
# depends on the chunk alone, not on which game rendered it or what that game did before: the
# images are the same bytes for any number of engines. 256 renders (~1.5 s) make the reloads ~3 %.
RENDER_CHUNK = int(os.environ.get("VLOC_EXPORT_RENDER_CHUNK", "256"))


class RenderJournal:
    """The render chunks already finished, one JSON line per chunk appended once its images are
    written (`rendered.jsonl` in the partial export): a resumed export renders only the others.
    A line cut by a kill, and any after it, are dropped on reading."""

    def __init__(self, path, resume):
        self.path, self.done = path, {}
        lines = []
        if resume and os.path.isfile(path):
            with open(path) as f:
                for line in f:
                    try:
                        d = json.loads(line)
                        self.done[(d["stage"], d["chunk"])] = d
                    except (ValueError, KeyError, TypeError):
                        break
                    lines.append(line if line.endswith("\n") else line + "\n")
        tmp = path + ".tmp"
        with open(tmp, "w") as f:
            f.writelines(lines)
        os.replace(tmp, path)
        self.f = open(path, "a")

    def kept(self, stage, i, chunk):
        """The poses of chunk `i` of `stage` if it was finished with these same jobs."""
        d = self.done.get((stage, i))
        if d and d["n"] == len(chunk) and d["first"] == os.path.basename(chunk[0][0]) and len(d["poses"]) == len(chunk):
            return [tuple(p) for p in d["poses"]]
        return None

    def add(self, stage, i, chunk, poses):
        self.f.write(json.dumps({"stage": stage, "chunk": i, "n": len(chunk), "first": os.path.basename(chunk[0][0]),
                                 "poses": [list(p) for p in poses]}) + "\n")
        self.f.flush()

    def close(self):
        self.f.close()


def render_chunk(eng, jobs):
    """One chunk of renders on `eng`: a fresh episode, then for each (path, x, y, yaw) in map
    units / degrees a warp, the view saved as JPEG at `path`; returns the engine's poses (m, deg)."""
    eng.new_episode()
    out = []
    for path, xu, yu, yaw in jobs:
        eng.teleport(xu, yu, yaw)
        px, py, pz, pa = eng.pose_units()
        save_jpeg(eng.image(), path)
        out.append((px / UNITS_PER_M, py / UNITS_PER_M, pz / UNITS_PER_M, wrap_deg(pa)))
    return out


def probe_worker(conn, spec):
    """A worker process: its own game on the static map, answering probe_cells and render_chunk
    requests."""
    try:
        eng = Engine(*spec)
    except BaseException as e:  # reported to the parent, which raises it
        conn.send(("error", f"engine start: {e}"))
        return
    conn.send(("ready", None))
    try:
        while True:
            msg = conn.recv()
            if msg is None:
                break
            try:
                conn.send(("ok", render_chunk(eng, msg[1]) if msg[0] == "render" else probe_cells(eng, *msg)))
            except BaseException as e:
                conn.send(("error", f"{type(e).__name__}: {e}"))
    finally:
        eng.close()


class ProbePool:
    """The exporter's own engine plus `engines - 1` worker processes with one game each; a request
    is cut into contiguous parts, one per engine, and the answers are joined in order."""

    MIN_PER_ENGINE = 4

    def __init__(self, eng, engines, spec):
        self.eng, self.workers = eng, []
        if engines > 1:
            import multiprocessing as mp
            ctx = mp.get_context("spawn")  # a forked child would share the parent's game
            for _ in range(engines - 1):
                parent, child = ctx.Pipe()
                p = ctx.Process(target=probe_worker, args=(child, spec), daemon=True)
                p.start()
                child.close()
                self.workers.append((p, parent))
            for p, conn in self.workers:
                kind, val = conn.recv()
                if kind != "ready":
                    self.close()
                    raise SidecarError(f"probe worker: {val}")

    def run(self, cmd, points, tics=0):
        n = min(1 + len(self.workers), max(1, len(points) // self.MIN_PER_ENGINE))
        if n == 1:
            return probe_cells(self.eng, cmd, points, tics)
        bounds = [len(points) * i // n for i in range(n + 1)]
        for w, (p, conn) in enumerate(self.workers[:n - 1]):
            conn.send((cmd, points[bounds[w + 1]:bounds[w + 2]], tics))
        out = probe_cells(self.eng, cmd, points[bounds[0]:bounds[1]], tics)
        for p, conn in self.workers[:n - 1]:
            kind, val = conn.recv()
            if kind != "ok":
                raise SidecarError(f"probe worker: {val}")
            out.extend(val)
        return out

    def render(self, jobs, prog=None, journal=None, stage=None):
        """render_chunk over `jobs` in chunks of RENDER_CHUNK, handed to whichever game is free
        (the workers and this process's own); the poses in the order of `jobs`. With a journal,
        the chunks it holds are kept, not rendered again, and each finished one is added to it."""
        chunks = [jobs[i:i + RENDER_CHUNK] for i in range(0, len(jobs), RENDER_CHUNK)]
        out = [None] * len(chunks)
        if journal is not None:
            for i, c in enumerate(chunks):
                out[i] = journal.kept(stage, i, c)
            kept = sum(1 for o in out if o is not None)
            if kept:
                log(f"resuming {stage}: {kept} of {len(chunks)} chunks of {RENDER_CHUNK} renders kept from an interrupted run")
        todo = [i for i in range(len(chunks)) if out[i] is None]
        busy = {}  # worker -> chunk
        nxt = 0  # index into todo
        done = sum(len(o) for o in out if o is not None)

        def finished(i, poses):
            nonlocal done
            out[i] = poses
            done += len(poses)
            if journal is not None:
                journal.add(stage, i, chunks[i], poses)

        def collect(w):
            kind, val = self.workers[w][1].recv()
            if kind != "ok":
                raise SidecarError(f"render worker: {val}")
            finished(busy.pop(w), val)

        def hand_out(w):
            nonlocal nxt
            busy[w] = todo[nxt]
            self.workers[w][1].send(("render", chunks[todo[nxt]]))
            nxt += 1

        for w in range(len(self.workers)):
            if nxt < len(todo):
                hand_out(w)
        while nxt < len(todo) or busy:
            if nxt < len(todo):
                i = todo[nxt]
                nxt += 1
                finished(i, render_chunk(self.eng, chunks[i]))
            for w in list(busy):
                # Wait only when this process has nothing left to render itself.
                if nxt >= len(todo) or self.workers[w][1].poll(0):
                    collect(w)
                    if nxt < len(todo):
                        hand_out(w)
            if prog:
                prog.update(done)
        return [p for c in out for p in c]

    def close(self):
        for p, conn in self.workers:
            try:
                conn.send(None)
            except OSError:
                pass
        for p, conn in self.workers:
            p.join(timeout=10)
            if p.is_alive():
                p.kill()
        self.workers = []


def setup_map(wad, map_name, original, workdir):
    """Return (iwad path, pwad path or None, geometry, doors opened)."""
    iwad = resolve_wad(wad)
    lumps = read_map_lumps(iwad, map_name)
    if original:
        return iwad, None, MapGeom(lumps), 0
    patched, opened = static_copy(lumps)
    pwad = os.path.join(workdir, f"static-{map_name.lower()}.wad")
    write_pwad(pwad, map_name, patched)
    return iwad, pwad, MapGeom(patched), opened


# ----------------------------------------------------------------------------------------------
# export
# ----------------------------------------------------------------------------------------------

def fmt(v):
    """Shortest round-trip text, with integers as '1' not '1.0' (stable bytes across runs)."""
    v = float(v)
    if v == 0:
        return "0"
    if v.is_integer() and abs(v) < 1e15:
        return str(int(v))
    return repr(v)


def write_json_atomic(path, obj):
    tmp = f"{path}.tmp{os.getpid()}"
    with open(tmp, "w") as f:
        json.dump(obj, f)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def write_csv(path, header, rows):
    with open(path, "w", newline="") as f:
        f.write(",".join(header) + "\n")
        for r in rows:
            f.write(",".join(x if isinstance(x, str) else fmt(x) if isinstance(x, float) else str(x) for x in r) + "\n")


def save_depth_png(mm, path):
    os.makedirs(os.path.dirname(path), exist_ok=True)
    Image.fromarray(np.ascontiguousarray(mm, dtype=np.uint16)).save(path, "PNG", compress_level=1)


def save_jpeg(img, path):
    os.makedirs(os.path.dirname(path), exist_ok=True)
    img.save(path, "JPEG", quality=JPEG_QUALITY)


class Exporter:
    def __init__(self, a):
        self.a = a
        self.cu = a.cell * UNITS_PER_M
        if abs(self.cu - round(self.cu)) > 1e-9 or int(round(self.cu)) % 2 != 0 or self.cu < 8:
            raise SidecarError(f"--cell {a.cell}: the cell must be an even number of map units "
                               f"(>= 8) at 32 units per metre, e.g. 1.0, 0.5, 0.25")
        self.cu = int(round(self.cu))
        self.rng = np.random.Generator(np.random.PCG64(a.seed))
        self.seconds = {}

    # -- cells and transitions --------------------------------------------------------------
    def grid(self, geom):
        cu = self.cu
        minx, miny, maxx, maxy = geom.bounds
        self.ox = int(math.floor(minx / cu)) * cu - cu + LATTICE_OFFSET_UNITS
        self.oy = int(math.floor(miny / cu)) * cu - cu + LATTICE_OFFSET_UNITS
        self.cols = int(math.ceil((maxx - self.ox) / cu)) + 1
        self.rows = int(math.ceil((maxy - self.oy) / cu)) + 1
        cc, rr = np.meshgrid(np.arange(self.cols), np.arange(self.rows))
        cx = self.ox + cc.ravel() * cu + cu // 2
        cy = self.oy + rr.ravel() * cu + cu // 2
        ok = geom.standable(cx, cy)
        self.candidate = ok.reshape(self.rows, self.cols)
        self.inside = (geom.sector_at(cx, cy) >= 0).reshape(self.rows, self.cols)

    def centre(self, c, r):
        return self.ox + c * self.cu + self.cu // 2, self.oy + r * self.cu + self.cu // 2

    def cell_of(self, xu, yu):
        return int(math.floor((xu - self.ox) / self.cu)), int(math.floor((yu - self.oy) / self.cu))

    def start_cell(self, geom):
        sx, sy, _ = geom.start
        c0, r0 = self.cell_of(sx, sy)
        best = None
        for dr in range(-2, 3):
            for dc in range(-2, 3):
                c, r = c0 + dc, r0 + dr
                if 0 <= c < self.cols and 0 <= r < self.rows and self.candidate[r, c]:
                    x, y = self.centre(c, r)
                    d = (x - sx) ** 2 + (y - sy) ** 2
                    if best is None or d < best[0]:
                        best = (d, c, r)
        if best is None:
            raise SidecarError(f"no standable cell near the player start ({sx / 32:.2f}, {sy / 32:.2f}) m")
        return best[1], best[2]

    def explore(self, eng, geom, engines=1, spec=None, ck=None, saved=None):
        """BFS over cells from the start; every (cell, heading, forward/backward) probed in the engine.
        Returns cells (list of (c, r) in BFS order), z per cell, and raw moves {(cell_idx, h, act): (c, r)}.

        Level-synchronous: a BFS level's probes (and then the validation of the cells they reach)
        are independent of each other in the static map (every probe starts at rest from a warp),
        so they are spread over `engines` game processes; the cells are then numbered in exactly
        the order of a one-engine, cell-by-cell BFS, whatever the number of engines.

        Between levels the whole search state is a few lists; it is written to `ck` at most every
        VLOC_EXPORT_CHECKPOINT_SECS seconds (default 30), and `saved` (that state, read back)
        continues the search where it stopped, with the same result."""
        tol = self.a.tol * self.cu
        k = tics_for(self.cu)
        bad = set()
        every = float(os.environ.get("VLOC_EXPORT_CHECKPOINT_SECS", "30"))
        last_ck = time.monotonic()
        pool = ProbePool(eng, engines, spec)
        try:
            def in_grid(c, r):
                return 0 <= c < self.cols and 0 <= r < self.rows and self.candidate[r, c] and (c, r) not in bad

            def validate(cells):
                # Solid things (columns, lamps, barrels) are not in the line geometry: a warp into
                # one leaves z at -32768 or on the thing's top. Validate every new cell in the engine.
                zs = pool.run("valid", [self.centre(c, r) for c, r in cells])
                for (c, r), zz in zip(cells, zs):
                    x, y = self.centre(c, r)
                    if zz < -30000 or abs(zz - geom.stand_z(x, y)) > 0.5:
                        bad.add((c, r))

            if saved is None:
                start = self.start_cell(geom)
                if in_grid(*start):
                    validate([start])
                if not in_grid(*start):
                    raise SidecarError(f"the start cell {start} is not a valid standing position in the engine")
                order, index, z = [start], {start: 0}, {}
                moves = {}
                frontier = [start]
                probes = 0
            else:
                order = [tuple(c) for c in saved["cells"]]
                index = {c: i for i, c in enumerate(order)}
                z = {tuple(c): v for c, v in saved["z"]}
                moves = {(i, h, b): j for i, h, b, j in saved["moves"]}
                bad.update(tuple(c) for c in saved["bad"])
                frontier = [tuple(c) for c in saved["frontier"]]
                probes = saved["probes"]
            max_cells = self.a.max_cells or 10 ** 9
            prog = Progress("transitions", self.candidate.sum() * 8)
            while frontier:
                readings = pool.run("probe", [self.centre(c, r) for c, r in frontier], k)
                probes += 8 * len(frontier)
                # Where each probe landed (None: blocked, slid sideways or overshot).
                landed = []
                for (c, r), cell_readings in zip(frontier, readings):
                    x, y = self.centre(c, r)
                    row = []
                    for j, (z0, px, py, pz) in enumerate(cell_readings):
                        h, backward = j // 2, j % 2 == 1
                        if h == 0 and not backward:
                            z[(c, r)] = z0
                        dx, dy = HEADING_DIRS[h]
                        if backward:
                            dx, dy = -dx, -dy
                        m = landing_steps(px - x, py - y, dx, dy, self.cu, tol, pz < z0 - 0.5)
                        row.append(None if m is None else (c + m * dx, r + m * dy))
                    landed.append(row)
                fresh = sorted({t for row in landed for t in row if t is not None and t not in index and in_grid(*t)})
                if fresh:
                    validate(fresh)
                nxt = []
                for (c, r), row in zip(frontier, landed):
                    for j, t in enumerate(row):
                        if t is None:
                            continue
                        if t not in index:
                            if not in_grid(*t):
                                continue
                            if len(order) >= max_cells:
                                continue  # outside the exported region: stays -1
                            index[t] = len(order)
                            order.append(t)
                            nxt.append(t)
                        moves[(index[(c, r)], j // 2, j % 2)] = index[t]
                frontier = nxt
                prog.update(probes, total=max(probes + len(frontier) * 8, probes))
                if ck and frontier and time.monotonic() - last_ck >= every:
                    write_json_atomic(ck, {"done": False, "cells": [list(c) for c in order],
                                           "z": [[list(c), v] for c, v in z.items()],
                                           "moves": [[i, h, b, j] for (i, h, b), j in moves.items()],
                                           "bad": [list(c) for c in bad], "frontier": [list(c) for c in frontier],
                                           "probes": probes, "engines": engines})
                    last_ck = time.monotonic()
            prog.finish(probes)
            self.probes = probes
            return order, z, moves
        finally:
            pool.close()

    # -- rendering ------------------------------------------------------------------------------
    def random_standable(self, geom, cells, n, cell_choice=None):
        """n uniformly random standable positions (units) within the exported cells."""
        out = []
        while len(out) < n:
            m = max(16, 2 * (n - len(out)))
            idx = self.rng.integers(0, len(cells), m) if cell_choice is None else cell_choice(m)
            off = self.rng.uniform(-0.5, 0.5, (m, 2)) * self.cu
            cx = np.array([self.centre(*cells[i])[0] for i in idx], np.float64) + off[:, 0]
            cy = np.array([self.centre(*cells[i])[1] for i in idx], np.float64) + off[:, 1]
            cx, cy = np.round(cx), np.round(cy)  # warp takes integer units
            ok = geom.standable(cx, cy)
            for i in np.nonzero(ok)[0]:
                if self.cell_of(cx[i], cy[i]) in self.cellset:
                    out.append((cx[i], cy[i]))
        return out[:n]

    def run(self):
        a = self.a
        t_all = time.monotonic()
        final = os.path.abspath(a.out)
        if os.path.exists(final):
            if not a.force:
                raise SidecarError(f"--out {a.out}: already exists (use --force to replace it)")
        parent = os.path.dirname(final) or "."
        os.makedirs(parent, exist_ok=True)
        # The export is built in a hidden directory beside --out and renamed at the end. An
        # interrupted run (SIGTERM, Ctrl-C, a crash, SIGKILL) leaves it there with what it has
        # finished; the same command later resumes from it: from the transitions (the BFS
        # checkpoint) and the finished chunks of the stages that render at known poses. A partial
        # export with a checkpoint made by other settings (or another version of this sidecar) is
        # not thrown away unasked: that takes --force. A bad-input error removes it.
        work = os.path.join(parent, f".vloc-export-{os.path.basename(final)}.partial")
        key = self.resume_key()
        resume = False
        if os.path.isdir(work):
            try:
                with open(os.path.join(work, "resume.json")) as f:
                    saved_key = json.load(f).get("key")
            except (OSError, ValueError):
                saved_key = None
            has_ck = os.path.isfile(os.path.join(work, "transitions.json"))
            resume = saved_key == key and has_ck
            if has_ck and not resume and not a.force:
                old = saved_key if isinstance(saved_key, dict) else {}
                differ = sorted(k for k in set(key) | set(old) if old.get(k) != key.get(k))
                raise SidecarError(f"--out {a.out}: an interrupted export with other settings ({', '.join(differ)}) is "
                                   f"kept in {work}; rerun it with the same settings and version to resume it, "
                                   f"or pass --force to discard it")
            if not resume:
                shutil.rmtree(work)
        if resume:
            # The checkpoint and the journal of finished render chunks (with their images) are
            # kept; everything else the stages after the checkpoint had written is redone.
            for e in os.listdir(work):
                if e not in ("resume.json", "transitions.json", "rendered.jsonl", "grid", "offline"):
                    p = os.path.join(work, e)
                    shutil.rmtree(p) if os.path.isdir(p) and not os.path.islink(p) else os.remove(p)
        else:
            os.makedirs(work)
            write_json_atomic(os.path.join(work, "resume.json"), {"key": key})
        try:
            summary = self._run(work, final, resume)
            os.remove(os.path.join(work, "resume.json"))
            os.remove(os.path.join(work, "transitions.json"))
            os.remove(os.path.join(work, "rendered.jsonl"))
            # The old export (--force) is moved aside, not deleted, before the new one takes its
            # place: a kill at any point leaves the old export whole, or the new one, or (between
            # the two renames) none, never a half-deleted directory a later command would read.
            old = os.path.join(parent, f".vloc-export-{os.path.basename(final)}.old")
            if os.path.exists(old):
                shutil.rmtree(old)
            if os.path.exists(final):
                os.rename(final, old)
            os.rename(work, final)
            shutil.rmtree(old, ignore_errors=True)
        except SidecarError:
            shutil.rmtree(work, ignore_errors=True)
            raise
        except BaseException:
            if os.path.isfile(os.path.join(work, "transitions.json")):
                log(f"interrupted: the finished stages are kept in {work}; the same command resumes from them")
            else:
                shutil.rmtree(work, ignore_errors=True)
            raise
        summary["seconds"]["total"] = round(time.monotonic() - t_all, 3)
        meta_path = os.path.join(final, "meta.json")
        meta = json.load(open(meta_path))
        meta["seconds"] = summary["seconds"]
        with open(meta_path, "w") as f:
            json.dump(meta, f, indent=2)
            f.write("\n")
        return summary

    def resume_key(self):
        """What an export's content depends on: a partial export resumes only under the same."""
        a = self.a
        return {"format": FORMAT, "sidecar": hashlib.sha256(open(__file__, "rb").read()).hexdigest(),
                "vizdoom": vzd.__version__, "wad": a.wad, "map": a.map.upper(), "cell": a.cell, "seed": a.seed,
                "max_cells": a.max_cells, "monsters": a.monsters, "original": a.original,
                "no_grid_images": a.no_grid_images, "loc_density": a.loc_density, "loc_spacing": a.loc_spacing,
                "walk_max": a.walk_max, "trajectories": a.trajectories, "positions": a.positions, "tol": a.tol,
                "name": a.name, "render_chunk": RENDER_CHUNK}

    def _run(self, work, final, resume=False):
        a = self.a
        t0 = time.monotonic()
        iwad, pwad, geom, opened = setup_map(a.wad, a.map, a.original, work)
        self.grid(geom)
        eng = Engine(iwad, pwad, a.map, False, a.seed)
        self.seconds["setup"] = round(time.monotonic() - t0, 3)

        t0 = time.monotonic()
        ck = os.path.join(work, "transitions.json")
        saved = None
        if resume:
            with open(ck) as f:
                saved = json.load(f)
            if not saved.get("done"):
                log(f"resuming {a.map.upper()}: the transitions from {len(saved['cells'])} cells found "
                    f"({saved['probes']} probes) by an interrupted run")
                resume = False
        if resume:
            d = saved
            cells = [tuple(c) for c in d["cells"]]
            zc = dict(zip(cells, d["z"]))
            moves = {(i, h, b): j for i, h, b, j in d["moves"]}
            self.probes, self.engines = d["probes"], d["engines"]
            self.seconds["transitions"] = d["seconds"]
            log(f"resuming {a.map.upper()}: the transitions of {len(cells)} cells from an interrupted run")
        else:
            # Probes run on several games only in the static copy: in the original map a probe
            # can trigger a lift or a door, and what later probes meet would depend on the order.
            self.engines = 1 if a.original else a.engines
            spec = (iwad, pwad, a.map, False, a.seed)
            cells, zc, moves = self.explore(eng, geom, self.engines, spec, ck, saved)
            self.seconds["transitions"] = round(time.monotonic() - t0, 3)
            write_json_atomic(ck, {"done": True, "cells": [list(c) for c in cells], "z": [zc[c] for c in cells],
                                   "moves": [[i, h, b, j] for (i, h, b), j in sorted(moves.items())],
                                   "probes": self.probes, "engines": self.engines,
                                   "seconds": self.seconds["transitions"]})
        self.cellset = set(cells)
        n_cells = len(cells)
        states = []  # (col, row, h, x, y, z, yaw)
        for i, (c, r) in enumerate(cells):
            x, y = self.centre(c, r)
            for h in range(4):
                states.append((c, r, h, x / UNITS_PER_M, y / UNITS_PER_M, zc[(c, r)] / UNITS_PER_M, 90.0 * h))
        trans = []
        for i in range(n_cells):
            for h in range(4):
                f = moves.get((i, h, 0))
                b = moves.get((i, h, 1))
                trans.append([4 * f + h if f is not None else -1, 4 * b + h if b is not None else -1,
                              4 * i + (h + 1) % 4, 4 * i + (h + 3) % 4])
        edges = sum(1 for t in trans for v in t[:2] if v >= 0)
        write_csv(os.path.join(work, "states.csv"), ["state", "col", "row", "heading", "x", "y", "z", "yaw_deg"],
                  [[s, st[0], st[1], st[2], float(st[3]), float(st[4]), float(st[5]), float(st[6])]
                   for s, st in enumerate(states)])
        write_csv(os.path.join(work, "transitions.csv"), ["state", "forward", "backward", "turn_left", "turn_right"],
                  [[s] + t for s, t in enumerate(trans)])
        cell_m = self.cu / UNITS_PER_M
        area = n_cells * cell_m * cell_m

        # static map (ROS map_server, trinary)
        t0 = time.monotonic()
        name = a.name or f"{os.path.splitext(os.path.basename(iwad))[0]}-{a.map.lower()}" + ("-original" if a.original else "")
        img = np.full((self.rows, self.cols), 205, np.uint8)
        img[self.inside] = 0
        for c, r in cells:
            img[r, c] = 254
        pgm = f"P5\n{self.cols} {self.rows}\n255\n".encode() + np.flipud(img).tobytes()
        ox_m, oy_m = self.ox / UNITS_PER_M, self.oy / UNITS_PER_M
        yaml = (f"image: map.pgm\nresolution: {fmt(cell_m)}\norigin: [{fmt(ox_m)}, {fmt(oy_m)}, 0]\n"
                f"negate: 0\noccupied_thresh: 0.65\nfree_thresh: 0.196\nmode: trinary\n")
        sm = os.path.join(work, "static-map")
        cell_m, ox_m, oy_m = self.cu / UNITS_PER_M, self.ox / UNITS_PER_M, self.oy / UNITS_PER_M
        os.makedirs(sm)
        open(os.path.join(sm, "map.pgm"), "wb").write(pgm)
        open(os.path.join(sm, "map.yaml"), "w").write(yaml)
        self.seconds["static_map"] = round(time.monotonic() - t0, 3)

        # Rendering: fresh episodes (probing walked over pickups), monsters only if asked. The
        # stages that render at poses known in advance (grid states, trajectory steps, sampled
        # positions) run in chunks on `render_engines` games; the localization walks, whose
        # course depends on the engine (a walk ends at a wall), on this process's game. Monsters
        # move, so with them (and in the original map, where a warp can trigger a lift) one game
        # renders everything.
        self.render_engines = 1 if (a.monsters or a.original) else a.engines
        self.journal = RenderJournal(os.path.join(work, "rendered.jsonl"), resume)
        if a.monsters:
            eng.close()
            eng = Engine(iwad, pwad, a.map, True, a.seed)
        t0 = time.monotonic()
        pool = ProbePool(eng, self.render_engines, (iwad, pwad, a.map, False, a.seed))
        self.seconds["render_engines_start"] = round(time.monotonic() - t0, 3)
        try:
            return self._render(a, work, final, eng, pool, geom, name, states, trans, cells, n_cells, area, edges, opened, iwad)
        finally:
            pool.close()
            self.journal.close()

    def _render(self, a, work, final, eng, pool, geom, name, states, trans, cells, n_cells, area, edges, opened, iwad):
        # grid-state images
        n_grid = 0
        if not a.no_grid_images:
            t0 = time.monotonic()
            rows = []
            jobs = []
            for s, st in enumerate(states):
                rel = f"{s // 1000:03d}/{s:06d}.jpg"
                x, y = self.centre(st[0], st[1])
                jobs.append((os.path.join(work, "grid", rel), x, y, st[6]))
                rows.append([rel, st[3], st[4], st[5], st[6], s])
            prog = Progress("grid_images", len(states))
            pool.render(jobs, prog, self.journal, "grid_images")
            prog.finish(len(states))
            write_csv(os.path.join(work, "grid", "poses.csv"), ["image", "x", "y", "z", "yaw_deg", "state"], rows)
            n_grid = len(rows)
            self.seconds["grid_images"] = round(time.monotonic() - t0, 3)

        # localization database: random straight walks, least-covered cells first (from a fresh
        # episode: what this game rendered before depends on the number of engines)
        t0 = time.monotonic()
        eng.new_episode()
        n_loc = max(1, int(round(a.loc_density * area)))
        cover = np.zeros(n_cells, np.int64)
        cidx = {c: i for i, c in enumerate(cells)}
        loc_rows = []
        prog = Progress("loc_images", n_loc)

        def least_covered(m):
            low = np.nonzero(cover == cover.min())[0]
            return low[self.rng.integers(0, len(low), m)]

        while len(loc_rows) < n_loc:
            (sx, sy), = self.random_standable(geom, cells, 1, least_covered)
            yaw = float(self.rng.uniform(0.0, 360.0))
            eng.teleport(sx, sy, yaw)
            walk_len = int(self.rng.integers(4, a.walk_max + 1))
            spacing_u = a.loc_spacing * UNITS_PER_M

            def capture():
                px, py, pz, pa = eng.pose_units()
                cell = self.cell_of(px, py)
                if cell not in cidx:
                    return None  # left the exported region
                n = len(loc_rows)
                rel = f"{n // 1000:03d}/{n:06d}.jpg"
                save_jpeg(eng.image(), os.path.join(work, "loc", rel))
                drel = f"depth/{n // 1000:03d}/{n:06d}.png"
                save_depth_png(eng.depth_mm(), os.path.join(work, "loc", drel))
                loc_rows.append([rel, px / UNITS_PER_M, py / UNITS_PER_M, pz / UNITS_PER_M, wrap_deg(pa), drel])
                cover[cidx[cell]] += 1
                return (px, py)

            # The first image at the (standable, in-region) start, at rest; then walk with
            # MOVE_FORWARD held, an image every loc_spacing metres; a tic with almost no progress
            # means a wall and ends the walk.
            last = capture()
            taken = 1
            eng.g.set_action([1, 0, 0])
            prev = last
            for tic in range(walk_len * int(spacing_u) + 12):
                if taken >= walk_len or len(loc_rows) >= n_loc or last is None:
                    break
                eng.g.advance_action(1, True)
                px, py, _, _ = eng.pose_units()
                # (the first tics from rest are slow: acceleration, not a wall)
                if tic > 6 and math.hypot(px - prev[0], py - prev[1]) < 0.5:
                    break  # blocked
                prev = (px, py)
                if math.hypot(px - last[0], py - last[1]) >= spacing_u:
                    last = capture()
                    taken += 1
            eng.g.set_action([0, 0, 0])
            eng.settle(first=0)
            prog.update(len(loc_rows))
        prog.finish(len(loc_rows))
        write_csv(os.path.join(work, "loc", "poses.csv"), ["image", "x", "y", "z", "yaw_deg", "depth"], loc_rows)
        self.seconds["loc_images"] = round(time.monotonic() - t0, 3)
        # The localization set is complete (nothing later touches loc/): a caller may index it
        # while the trajectories and positions render. The directory is renamed at the end.
        sys.stderr.write(f"stage-done loc {os.path.abspath(os.path.join(work, 'loc'))}\n")
        sys.stderr.flush()

        # offline IG-Net data: expert trajectories (shortest paths, forward/turn_left/turn_right)
        t0 = time.monotonic()
        traj_rows = []
        n_traj = 0
        ig = [("forward", 0), ("turn_left", 2), ("turn_right", 3)]
        attempts = 0
        jobs = []
        while n_traj < a.trajectories and n_cells > 1:
            attempts += 1
            if attempts > 50 * a.trajectories + 100:
                raise SidecarError(f"only {n_traj} of {a.trajectories} start/goal pairs were connected")
            s0 = int(self.rng.integers(0, len(states)))
            gcell = int(self.rng.integers(0, n_cells))
            if gcell == s0 // 4:
                continue
            path = self.shortest(trans, s0, gcell, ig)
            if path is None:
                continue
            for step, (s, act) in enumerate(path):
                st = states[s]
                x, y = self.centre(st[0], st[1])
                rel = f"traj/{n_traj:04d}/{step:04d}.jpg"
                jobs.append((os.path.join(work, "offline", rel), x, y, st[6]))
                traj_rows.append([n_traj, step, rel, st[3], st[4], st[5], st[6], s, act or ""])
            n_traj += 1
        prog = Progress("trajectories", len(jobs))
        pool.render(jobs, prog, self.journal, "trajectories")
        prog.finish(len(jobs))
        os.makedirs(os.path.join(work, "offline"), exist_ok=True)
        write_csv(os.path.join(work, "offline", "trajectories.csv"),
                  ["trajectory", "step", "image", "x", "y", "z", "yaw_deg", "state", "action"], traj_rows)
        self.seconds["trajectories"] = round(time.monotonic() - t0, 3)

        # uniformly sampled posed images
        t0 = time.monotonic()
        pts = self.random_standable(geom, cells, a.positions)
        jobs, rels = [], []
        for i, (x, y) in enumerate(pts):
            yaw = float(self.rng.uniform(0.0, 360.0))
            rel = f"{i // 1000:03d}/{i:06d}.jpg"
            jobs.append((os.path.join(work, "offline", "positions", rel), x, y, yaw))
            rels.append(rel)
        prog = Progress("positions", len(jobs))
        poses = pool.render(jobs, prog, self.journal, "positions")
        prog.finish(len(jobs))
        pos_rows = [[rel, px, py, pz, pa] for rel, (px, py, pz, pa) in zip(rels, poses)]
        os.makedirs(os.path.join(work, "offline", "positions"), exist_ok=True)
        write_csv(os.path.join(work, "offline", "positions", "poses.csv"), ["image", "x", "y", "z", "yaw_deg"], pos_rows)
        self.seconds["positions"] = round(time.monotonic() - t0, 3)
        eng.close()

        # the static map also goes to static-maps/<name>/ (written atomically per file)
        sm = os.path.join(work, "static-map")
        cell_m, ox_m, oy_m = self.cu / UNITS_PER_M, self.ox / UNITS_PER_M, self.oy / UNITS_PER_M
        smdir = os.path.join(a.static_maps, name)
        os.makedirs(smdir, exist_ok=True)
        for fn in ("map.pgm", "map.yaml"):
            tmp = os.path.join(smdir, f".{fn}.tmp{os.getpid()}")
            shutil.copyfile(os.path.join(sm, fn), tmp)
            os.replace(tmp, os.path.join(smdir, fn))

        counts = {"cells": n_cells, "states": len(states), "edges": edges, "loc_images": len(loc_rows),
                  "grid_images": n_grid, "trajectories": n_traj, "trajectory_images": len(traj_rows),
                  "positions": len(pos_rows), "probes": self.probes, "doors_opened": opened}
        meta = {
            "format": FORMAT, "wad": os.path.splitext(os.path.basename(iwad))[0], "map": a.map.upper(),
            "cell_m": cell_m, "seed": a.seed, "static_map": name, "units": "1 m = 32 map units",
            "grid": {"origin_x": ox_m, "origin_y": oy_m, "resolution": cell_m, "cols": self.cols, "rows": self.rows},
            "headings": 4, "counts": counts, "walkable_area_m2": area,
            "image": {"width": IMAGE_SIZE, "height": IMAGE_SIZE, "render": "320x240 -> centre crop 240x240 -> bilinear 224x224",
                      "format": f"jpeg q{JPEG_QUALITY}", "hfov_deg": 73.74,
                      "depth": {"images": "loc/ (poses.csv column depth)", "format": "png 16-bit, millimetres along the optical axis, 0 = unknown",
                                "source": "vizdoom depth buffer, 8-bit: one level = 0.222 m", "resize": "nearest"}},
            "seconds": self.seconds,
            "options": {"monsters": a.monsters, "original": a.original, "max_cells": a.max_cells,
                        "grid_images": not a.no_grid_images, "loc_density": a.loc_density,
                        "loc_spacing_m": a.loc_spacing, "walk_max": a.walk_max, "tolerance_cells": a.tol,
                        "tics_per_cell": tics_for(self.cu)},
            "engines": {"transitions": self.engines, "rendering": self.render_engines},
            "start": {"x": geom.start[0] / UNITS_PER_M, "y": geom.start[1] / UNITS_PER_M, "yaw_deg": geom.start[2]},
            "vizdoom_version": vzd.__version__,
        }
        with open(os.path.join(work, "meta.json"), "w") as f:
            json.dump(meta, f, indent=2)
            f.write("\n")
        return {"out": final, "static_map": os.path.join(os.path.abspath(a.static_maps), name),
                "counts": counts, "walkable_area_m2": area, "seconds": self.seconds}

    @staticmethod
    def shortest(trans, s0, gcell, actions):
        """BFS on the directed state graph from s0 to any state of cell gcell; [(state, action|None)]."""
        parent = {s0: None}
        q = collections.deque([s0])
        hit = None
        while q:
            s = q.popleft()
            if s // 4 == gcell:
                hit = s
                break
            for name, col in actions:
                t = trans[s][col]
                if t >= 0 and t not in parent:
                    parent[t] = (s, name)
                    q.append(t)
        if hit is None:
            return None
        path = [(hit, None)]
        while parent[path[-1][0]] is not None:
            prev, name = parent[path[-1][0]]
            path.append((prev, name))
        path.reverse()
        # path[i] = (state, action taken at it); the last (goal) row has no action.
        return path


# ----------------------------------------------------------------------------------------------
# serve
# ----------------------------------------------------------------------------------------------

def png_b64(img):
    buf = io.BytesIO()
    img.save(buf, "PNG", compress_level=1)
    return base64.b64encode(buf.getvalue()).decode("ascii")


def serve(a):
    work = tempfile.mkdtemp(prefix="vloc-serve-")
    try:
        iwad, pwad, geom, _ = setup_map(a.wad, a.map, a.original, work)
        eng = Engine(iwad, pwad, a.map, a.monsters, a.seed)
        step_u = a.step_m * UNITS_PER_M
        k = tics_for(step_u)
        if a.tol_m is None:
            a.tol_m = a.step_m / 2
        tol = a.tol_m * UNITS_PER_M
        out = sys.stdout

        def send(obj):
            out.write(json.dumps(obj) + "\n")
            out.flush()

        send({"hello": SERVE_PROTOCOL, "vizdoom": vzd.__version__, "python": sys.version.split()[0],
              "numpy": np.__version__, "wad": os.path.basename(iwad), "map": a.map.upper(),
              "static": not a.original, "monsters": a.monsters, "step_m": a.step_m, "turn_deg": a.turn_deg,
              "tics_per_step": k, "tolerance_m": a.tol_m, "width": IMAGE_SIZE, "height": IMAGE_SIZE,
              "image": "png-base64"})

        def result(blocked, render=True):
            px, py, pz, pa = eng.pose_units()
            r = {"ok": True, "x": px / UNITS_PER_M, "y": py / UNITS_PER_M, "z": pz / UNITS_PER_M,
                 "yaw_deg": wrap_deg(pa), "blocked": blocked}
            if render:
                r["image"] = png_b64(eng.image())
            return r

        for line in sys.stdin:
            line = line.strip()
            if not line:
                continue
            try:
                req = json.loads(line)
                cmd = req.get("cmd")
                render = bool(req.get("image", True))
                if cmd == "reset":
                    x, y, yaw = (float(req[k_]) for k_ in ("x", "y", "yaw_deg"))
                    if not all(math.isfinite(v) for v in (x, y, yaw)):
                        raise SidecarError("reset: x, y, yaw_deg must be finite numbers")
                    xu, yu = round(x * UNITS_PER_M), round(y * UNITS_PER_M)
                    if not geom.standable([xu], [yu])[0]:
                        raise SidecarError(f"reset: ({x:.3f}, {y:.3f}) m is not a standing position on {a.map.upper()}")
                    eng.teleport(xu, yu, yaw)
                    send(result(False, render))
                elif cmd == "step":
                    act = req.get("action")
                    px, py, _, pa = eng.pose_units()
                    if act in ("turn_left", "turn_right"):
                        eng.turn_to(pa + (a.turn_deg if act == "turn_left" else -a.turn_deg))
                        send(result(False, render))
                    elif act in ("forward", "backward"):
                        sign = 1.0 if act == "forward" else -1.0
                        _, _, z0, _ = eng.pose_units()
                        qx, qy, qz, _ = eng.press(act == "backward", k)
                        ca, sa = math.cos(math.radians(pa)), math.sin(math.radians(pa))
                        # The export's edge rule in the agent's frame (see landing_steps).
                        m = landing_steps(qx - px, qy - py, sign * ca, sign * sa, step_u, tol, qz < z0 - 0.5)
                        # As in the export, the nominal target itself must be a standing position
                        # (a stop short at a wall within tol of an unstandable target is blocked).
                        blocked = m is None or not geom.standable(
                            [round(px + m * step_u * sign * ca)], [round(py + m * step_u * sign * sa)])[0]
                        send(result(bool(blocked), render))
                    else:
                        raise SidecarError(f"step: unknown action {act!r} (forward, backward, turn_left, turn_right)")
                elif cmd == "observe":
                    send(result(False, True))
                elif cmd == "close":
                    send({"ok": True, "closed": True})
                    break
                else:
                    raise SidecarError(f"unknown cmd {cmd!r} (reset, step, observe, close)")
            except (SidecarError, KeyError, ValueError, TypeError) as e:
                send({"ok": False, "error": str(e) if not isinstance(e, KeyError) else f"missing field {e}"})
        eng.close()
    finally:
        shutil.rmtree(work, ignore_errors=True)


def main(argv=None):
    p = argparse.ArgumentParser(prog="vloc_doom.py", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="role", required=True)
    e = sub.add_parser("export", help="export a map to a vloc-doom-export/1 directory")
    e.add_argument("--wad", default="freedoom2")
    e.add_argument("--map", default="MAP01")
    e.add_argument("--out", required=True)
    e.add_argument("--cell", type=float, default=1.0, help="cell size in metres (even number of map units)")
    e.add_argument("--seed", type=int, default=0)
    e.add_argument("--max-cells", type=int, default=0, help="export only the N cells nearest (BFS) to the start")
    e.add_argument("--monsters", action="store_true")
    e.add_argument("--original", action="store_true", help="the untouched map (closed doors, specials)")
    e.add_argument("--no-grid-images", action="store_true")
    e.add_argument("--loc-density", type=float, default=1.0, help="localization images per m2")
    e.add_argument("--loc-spacing", type=float, default=0.5, help="metres between images along a walk")
    e.add_argument("--walk-max", type=int, default=12, help="max images per straight walk")
    e.add_argument("--trajectories", type=int, default=200)
    e.add_argument("--positions", type=int, default=2000)
    e.add_argument("--tol", type=float, default=0.5,
                   help="edge tolerance (Chebyshev distance of the rest point to the neighbour centre) in cells")
    e.add_argument("--name", default=None, help="static map name (default WAD-map, e.g. freedoom2-map01)")
    e.add_argument("--static-maps", default="static-maps")
    e.add_argument("--force", action="store_true", help="replace --out if it exists, and discard an interrupted export made with other settings")
    e.add_argument("--engines", type=int, default=len(os.sched_getaffinity(0)),
                   help="game processes for the probes of the transitions stage (default: the CPUs this process may use)")
    s = sub.add_parser("serve", help="live bridge over stdin/stdout (JSON lines)")
    s.add_argument("--wad", default="freedoom2")
    s.add_argument("--map", default="MAP01")
    s.add_argument("--original", action="store_true")
    s.add_argument("--monsters", action="store_true")
    s.add_argument("--step-m", type=float, default=1.0)
    s.add_argument("--turn-deg", type=float, default=90.0)
    s.add_argument("--tol-m", type=float, default=None,
                   help="blocked unless the rest point is within this of the nominal target (default step/2)")
    s.add_argument("--seed", type=int, default=0)
    a = p.parse_args(argv)
    # SIGTERM (a stopped job, a killed parent) unwinds like an error: the export's temp dir is
    # removed and the games, this process's and the probe workers', are closed.
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))
    try:
        if a.role == "export":
            if a.engines < 1:
                raise SidecarError("--engines must be >= 1")
            for name in ("trajectories", "positions", "max_cells"):
                if getattr(a, name) < 0:
                    raise SidecarError(f"--{name.replace('_', '-')} must be >= 0")
            if not (a.loc_density > 0 and a.loc_spacing > 0 and a.walk_max >= 4 and 0 < a.tol <= 0.5):
                raise SidecarError("--loc-density, --loc-spacing > 0, --walk-max >= 4, 0 < --tol <= 0.5 expected")
            summary = Exporter(a).run()
            c = summary["counts"]
            log(f"exported {a.map.upper()}: {c['cells']} cells, {c['states']} states, {c['edges']} edges, "
                f"{c['loc_images']} loc + {c['grid_images']} grid + {c['trajectory_images']} trajectory + "
                f"{c['positions']} position images, {summary['walkable_area_m2']:.0f} m2, "
                f"{summary['seconds']['total']:.1f} s -> {summary['out']}")
            sys.stdout.write(json.dumps(summary) + "\n")
        else:
            if not (a.step_m > 0 and (a.tol_m is None or a.tol_m > 0)):
                raise SidecarError("--step-m and --tol-m must be > 0")
            serve(a)
    except SidecarError as e:
        sys.stderr.write(f"error: {e}\n")
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
