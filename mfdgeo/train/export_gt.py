"""Ground truth of a test split: `python -m mfdgeo.train.export_gt --data_path DIR --split NAME`.

Writes `splits/NAME/gt_depths.npz` (key "data", one [H, W] map per test line)
computed from the velodyne points exactly as Monodepth2's export_gt_depth.py,
so that published numbers stay comparable. `--split_dir` points elsewhere
than DIR/splits; `--dense` takes the 16-bit PNG ground truth instead (the
improved ground truth of the paper's appendix, proj_depth/groundtruth).
"""

from __future__ import annotations

import argparse
import os

import numpy as np
from tqdm import tqdm

from .datasets.kitti import SIDE_TO_CAMERA, load_dense_depth, read_split
from .kitti_format import frame_name, generate_depth_map


def export(
    data_path, split: str, split_dir=None, dense: bool = False, progress: bool = True
) -> str:
    split_dir = split_dir or os.path.join(data_path, "splits")
    entries = read_split(os.path.join(split_dir, split, "test_files.txt"))
    depths = []
    for folder, frame, side in tqdm(entries, desc="ground truth", disable=not progress):
        camera = SIDE_TO_CAMERA[side]
        if dense:
            path = os.path.join(
                data_path,
                folder,
                "proj_depth",
                "groundtruth",
                f"image_0{camera}",
                frame_name(frame),
            )
            if not os.path.isfile(path):
                raise FileNotFoundError(f"missing dense ground truth {path}")
            depths.append(load_dense_depth(path))
        else:
            calib_dir = os.path.join(data_path, folder.split("/")[0])
            velo = os.path.join(
                data_path, folder, "velodyne_points", "data", frame_name(frame, ".bin")
            )
            if not os.path.isfile(velo):
                raise FileNotFoundError(f"missing velodyne points {velo}")
            depths.append(generate_depth_map(calib_dir, velo, camera).astype(np.float32))
    out = os.path.join(split_dir, split, "gt_depths.npz")
    np.savez_compressed(out, data=np.array(depths))
    return out


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data_path", required=True)
    parser.add_argument("--split", required=True)
    parser.add_argument("--split_dir", default=None)
    parser.add_argument("--dense", action="store_true")
    args = parser.parse_args(argv)
    print(f"wrote {export(args.data_path, args.split, args.split_dir, args.dense)}")


if __name__ == "__main__":
    main()
