"""Drives in time: `dqi synth --drive`, sequences at 10 frames/s in KITTI's tracking layout.

A drive is the ego car driving down a long straight street for 30-120 s (`--seconds A:B`): the static world
(buildings, trees, poles, parked cars, lane markings, junctions) is laid out along the road once and moves
past as the ego advances; cars, vans, trucks and buses drive in their lanes (some oncoming) at their own
speeds, following each other (the intelligent driver model), overtaking the ego or overtaken by it;
cyclists ride on the cycle track and pedestrians walk on the sidewalks. A share of the drives (`--clean-share`)
stays clean; on the others, failure episodes happen in time (below). Drive i depends only on (seed, i) and
the settings, frame f of it only on the drive and f: a rerun resumes, a larger `--n` adds drives.

Layout (DIR is `--out`):

    DIR/synth.json                          generator, version, seed, size, seconds, clean share, fps, drives
    DIR/training/image_02/DDDD/FFFFFF.png   frame FFFFFF (6 digits, from 0) of drive DDDD (4 digits, from 0)
    DIR/training/label_02/DDDD.txt          KITTI tracking labels of drive DDDD: every object of every frame
    DIR/training/calib/DDDD.txt             KITTI tracking calib: P0-P3 the camera, R_rect / Tr_velo_cam /
                                            Tr_imu_velo identity
    DIR/training/drives.csv                 one row per drive
    DIR/training/schedule.csv               one row per failure episode (clean drives have none)
    DIR/.frames/DDDD/FFFFFF.txt             one frame's label lines, written before its image: what a rerun
                                            keeps; label_02/DDDD.txt is made from them when the drive is done

`label_02/DDDD.txt`: one line per object per frame, frames in order, 17 space-separated fields as the KITTI
tracking devkit has them: frame, track_id, type, truncated, occluded, alpha, left, top, right, bottom
(pixels), h, w, l (metres), x, y, z (camera coordinates, metres), rotation_y. The last 15 are those of
`dqi synth`'s object labels (docs/synth.md: types, truncation as a float in [0, 1], occlusion 0-2 from the
id map, DontCare ignore regions). A track id is the object's number in its drive's world: the same object
keeps it in every frame it is seen in (also when it leaves the view and comes back); ids are not
consecutive. DontCare lines have track id -1 (and the -1 / -10 / -1000 placeholders).

`drives.csv` columns: drive (DDDD), frames, fps, seconds (frames / fps), clean (1: no episode), seed (the
world seed), timeofday and weather (at the start), ego_speed (mean, m/s), lanes (driving lanes).

`schedule.csv` columns, one row per episode, in drive then time order:

    drive            DDDD
    episode          its number within the drive, from 0
    kind             fog, dusk, rain, tunnel_exit, lens_dirt, lens_drops, noise_burst, motion_blur
    start_frame      the first frame the episode touches
    end_frame        the last frame it touches (inclusive)
    start_s, end_s   start_frame / fps and end_frame / fps (frame f is at f / fps seconds)
    severity         peak severity in [0, 1]
    ramp_in_frames   frames over which it ramps in
    ramp_out_frames  frames over which it ramps out (0 for a dusk episode, which lasts to the drive's end)

The intensity of an episode at frame f is 0 outside [start_frame, end_frame] and
min(1, (f - start_frame + 1) / (ramp_in_frames + 1), (end_frame - f + 1) / (ramp_out_frames + 1)) inside it
(`dqi.datasets.kitti_tracking.Episode.intensity`); the effect at intensity w of an episode of severity s:

    fog          a fog bank, fog by depth (the renderer's fog_visibility): visibility 3.912 / (w beta),
                 beta = 3.912 / V, V = 250 m x (10 / 250)^s (s = 1: 10 m)
    dusk         dusk to night: the frame blends day -> dusk -> night (or dusk -> night) with w, the exposure
                 falls by 1.6 s w stops and the sensor noise rises by 6 s w; lasts to the drive's end
    rain         rain onset: the frame blends to the renderer's rain with w, and dqi.synth.artifacts' rain at
                 c = s w (streaks, blur, darkening)
    tunnel_exit  over-exposure at a tunnel exit: exposure + (1 + 2.6 s) w stops (fast in, the camera adapting out)
    lens_dirt    dirt on the lens: dark soft blotches, more and larger with s, each fading in as w grows
    lens_drops   drops on the lens: discs that blur and brighten what is behind them, likewise
    noise_burst  sensor noise sigma + 48 s w (the renderer's noise)
    motion_blur  motion blur (the renderer's) of (6 + 34 s) w pixels at 1242 px width (scaled), and
                 dqi.synth.artifacts' speed at c = s w

Episodes of a drive never overlap; a dusk episode, when there is one, is the last.
"""

from __future__ import annotations

FPS = 10
DRIVE_VERSION = "1"  # bump when the same (seed, drive, frame, settings) would draw another frame
KINDS = ("fog", "dusk", "rain", "tunnel_exit", "lens_dirt", "lens_drops", "noise_burst", "motion_blur")
SCHEDULE_COLUMNS = ("drive", "episode", "kind", "start_frame", "end_frame", "start_s", "end_s", "severity",
                    "ramp_in_frames", "ramp_out_frames")
DRIVE_COLUMNS = ("drive", "frames", "fps", "seconds", "clean", "seed", "timeofday", "weather", "ego_speed", "lanes")
