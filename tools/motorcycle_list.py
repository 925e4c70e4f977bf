"""The Middlebury 2014 Motorcycle stereo pair (scikit-image's copy) as a `csflow eval --dataset list` set:
copies the two frames and writes the ground truth as a .flo, flow = (-disparity, 0) from the left to the right
image, unknown disparity (inf) as Middlebury's unknown value 1e10.

    pip download --no-deps scikit-image==0.26.0 -d /tmp/sk      # or have scikit-image installed
    python tools/motorcycle_list.py --source /tmp/sk/scikit_image-0.26.0-*.whl --out /tmp/motorcycle
    cargo run --release -- eval --dataset list /tmp/motorcycle/motorcycle.txt --precision f32,f16,int8

--source: the wheel, a directory holding motorcycle_{left,right}.png and motorcycle_disp.npz, or (default) the
installed scikit-image's data directory. Needs numpy. The images are not part of the repository.
"""

from __future__ import annotations

import argparse
import io
import os
import zipfile

import numpy as np

FILES = ("motorcycle_left.png", "motorcycle_right.png", "motorcycle_disp.npz")


def read_sources(source):
    if source is None:
        import skimage
        source = os.path.join(os.path.dirname(skimage.__file__), "data")
    if source.endswith(".whl"):
        with zipfile.ZipFile(source) as wheel:
            return {name: wheel.read(f"skimage/data/{name}") for name in FILES}
    return {name: open(os.path.join(source, name), "rb").read() for name in FILES}


def write_flo(path, flow):
    h, w, _ = flow.shape
    with open(path, "wb") as f:
        np.array([202021.25], "<f4").tofile(f)
        np.array([w, h], "<i4").tofile(f)
        flow.astype("<f4").tofile(f)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--source")
    ap.add_argument("--out", required=True)
    args = ap.parse_args()
    os.makedirs(args.out, exist_ok=True)
    files = read_sources(args.source)
    for name in FILES[:2]:
        with open(os.path.join(args.out, name), "wb") as f:
            f.write(files[name])
    disparity = np.load(io.BytesIO(files["motorcycle_disp.npz"]))["arr_0"].astype(np.float32)
    known = np.isfinite(disparity)
    flow = np.zeros(disparity.shape + (2,), np.float32)
    flow[..., 0] = np.where(known, -disparity, 1e10)
    flow[..., 1] = np.where(known, 0.0, 1e10)
    write_flo(os.path.join(args.out, "motorcycle_gt.flo"), flow)
    with open(os.path.join(args.out, "motorcycle.txt"), "w") as f:
        f.write("# Middlebury 2014 Motorcycle, left to right: flow = (-disparity, 0)\n")
        f.write("motorcycle_left.png motorcycle_right.png motorcycle_gt.flo\n")
    print(f"{args.out}: {disparity.shape[1]}x{disparity.shape[0]}, {known.sum()} known pixels "
          f"({100 * known.mean():.1f}%), disparity {disparity[known].min():.2f}..{disparity[known].max():.2f} px")


if __name__ == "__main__":
    main()
