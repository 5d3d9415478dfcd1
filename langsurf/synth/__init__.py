"""Procedural scenes with ground truth, for tests, the demo and benchmarks (`langsurf synth OUT`).

A room (textured tiled floor, four brick or plaster walls, no ceiling) with `objects` textured primitives
(boxes, spheres, cylinders) of named colours standing on the floor around the origin; at least one colour is
used by two objects. Cameras stand on a ring around the objects (radius ~3.2 m, `arc` degrees of it, 360 by
default), their height rising and falling twice around it between ~1.45 m and ~2.1 m, and look at the scene
centre. Images are ray cast with open3d's RaycastingScene (headless), with view-independent
shading (albedo x (ambient + sun with hard shadows)) and supersampled anti-aliasing. The seed fixes everything.

Light and materials are options of SynthConfig (ambient, sun, room, pattern, pattern_shade, specular, glossy,
colours); two named presets (PRESETS, `--preset`): "easy", the default (soft light: a face turned from the sun
keeps ~62% of its light; a light room; plain objects of chromatic colours), and "hard", a real room's light
(ambient 0.3 + sun 0.75: a face turned away gets a third to a half of the lit face's light, with cast shadows; a
dark grey room; each object plain, checkered, striped or blotched in its colour and a darker or lighter shade;
half of them glossy with white highlights; black and white objects among the colours).

World frame: z up, metres, floor at z = 0. Poses: world-to-camera, OpenCV axes (x right, y down, z forward),
x_cam = R @ x_world + t. Pixel (i, j) covers [i, i+1] x [j, j+1] (COLMAP's convention: its centre is
(i + 0.5, j + 0.5)); ground-truth maps are sampled at pixel centres.

Layout of OUT (N views named view_000 ... in pose order):

    images/view_000.png ...          8-bit sRGB
    sparse/0/cameras.txt             COLMAP text model of the true poses: one PINHOLE camera (fx fy cx cy)
    sparse/0/images.txt              IMAGE_ID QW QX QY QZ TX TY TZ 1 NAME (world-to-camera), empty 2D points
    sparse/0/points3D.txt            ~150 visible surface points per view with their rendered colour,
                                     error 0, empty tracks
    gt/scene.json                    categories (list of colour names), instances (id, category, category_id,
                                     primitive, rgb base colour, center, size, yaw, bounds [[min],[max]]),
                                     room extent, light, camera intrinsics, views (name, R, t, center,
                                     labelled), the config
    gt/depth/view_000.npy            float32 [H, W]: camera z (metres) of the surface hit by the pixel centre's
                                     ray; 0 where nothing is hit
    gt/normal/view_000.npy           float32 [H, W, 3]: unit camera-space surface normal (analytic on spheres
                                     and cylinders), facing the camera; 0 where nothing is hit
    gt/instance/view_000.npy         int16 [H, W]: instance id (index into scene.json instances), -1 = no object
    gt/category/view_000.npy         int16 [H, W]: category id (index into scene.json categories), -1 = none
    gt/labels/view_000.json          every `label_every`-th view (0, 4, 8, ...), LERF-OVS style:
                                     {"info": {name, width, height}, "objects": [{category, category_id,
                                     instance, bbox [x0, y0, x1, y1] (pixel edges, x1/y1 exclusive), area,
                                     segmentation [[x, y], ...] (largest outer contour), rle (exact mask,
                                     COCO uncompressed, column-major: labels.rle_decode)}]}
                                     one entry per visible instance (two red boxes: two "red" entries)
    gt/points.ply                    binary PLY of uniform surface samples (6000/m^2 on objects, 150/m^2 on
                                     the room): x y z nx ny nz red green blue label instance (int; label =
                                     category id, both -1 on the room); colour = the view-independent shading
"""

from langsurf.synth.generate import SynthResult, generate
from langsurf.synth.labels import rle_decode
from langsurf.synth.layout import COLOURS, PRESETS, SynthConfig, preset_config

__all__ = ["COLOURS", "PRESETS", "SynthConfig", "SynthResult", "generate", "preset_config", "rle_decode"]
