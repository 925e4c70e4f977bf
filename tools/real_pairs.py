"""Real frame pairs for the int8 accuracy work (issue 11), written as PNGs to --out (not part of the
repository: the sources' licences and sizes keep them out). Two strictly separate sets:

* test/ (held out: never used to calibrate) -- Middlebury 2014 Motorcycle from scikit-image's data at
  741x500 and resized to 1024x436 (with its ground truth as .flo, flow = (-disparity, 0)); OpenCV's
  RubberWhale and Basketball pairs and vtest.avi frames 300,301 (static camera, pedestrians), each resized
  to 1024x436.
* calib/ (calibration only) -- tree.avi frames 20,21 and 50,51 and Megamind.avi frames 100,101 and
  250,251, resized to 1024x436. `csflow quantize --calib DIR/calib ...` takes them.

    python tools/real_pairs.py --opencv-doc DIR --out /tmp/real [--fixture tests/fixtures/real]

--fixture: also writes the committed test fixture `vtest_{1,2}.png`, the 256x192 crop at x=160, y=128 of
vtest.avi frames 300 and 301 (native size; the crop with the most change between the two frames).

--opencv-doc: where `opencv-doc` is unpacked (`apt-get download opencv-doc && dpkg-deb -x opencv-doc_*.deb
DIR`). Needs numpy, opencv-python-headless and scikit-image (or --skimage-data, a directory holding
motorcycle_{left,right}.png and motorcycle_disp.npz).
"""

from __future__ import annotations

import argparse
import os

import cv2
import numpy as np

SIZE = (1024, 436)  # width, height: the test resolution


def write_flo(path, flow):
    h, w, _ = flow.shape
    with open(path, "wb") as f:
        np.array([202021.25], "<f4").tofile(f)
        np.array([w, h], "<i4").tofile(f)
        flow.astype("<f4").tofile(f)


def video_frames(path, indices):
    cap = cv2.VideoCapture(path)
    frames, i = {}, 0
    while len(frames) < len(indices):
        ok, frame = cap.read()
        if not ok:
            raise SystemExit(f"{path}: only {i} frames")
        if i in indices:
            frames[i] = frame
        i += 1
    return [frames[i] for i in indices]


def save(out, name, a, b, resize=True):
    os.makedirs(out, exist_ok=True)
    for suffix, img in (("1", a), ("2", b)):
        if resize:
            img = cv2.resize(img, SIZE, interpolation=cv2.INTER_AREA)
        cv2.imwrite(os.path.join(out, f"{name}_{suffix}.png"), img)


def motorcycle(test, data):
    if data is None:
        import skimage

        data = os.path.join(os.path.dirname(skimage.__file__), "data")
    left = cv2.imread(os.path.join(data, "motorcycle_left.png"))
    right = cv2.imread(os.path.join(data, "motorcycle_right.png"))
    disp = np.load(os.path.join(data, "motorcycle_disp.npz"))["arr_0"].astype(np.float32)
    for name, (w, h) in (("motorcycle741", (741, 500)), ("motorcycle", SIZE)):
        save(test, name, left, right, resize=(w, h) != (741, 500))
        d = cv2.resize(np.where(np.isfinite(disp), disp, 0), (w, h), interpolation=cv2.INTER_NEAREST)
        known = cv2.resize(np.isfinite(disp).astype(np.uint8), (w, h), interpolation=cv2.INTER_NEAREST) > 0
        flow = np.zeros((h, w, 2), np.float32)
        flow[..., 0] = np.where(known, -d * w / 741.0, 1e10)
        flow[..., 1] = np.where(known, 0.0, 1e10)
        write_flo(os.path.join(test, f"{name}_gt.flo"), flow)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--opencv-doc", required=True)
    ap.add_argument("--skimage-data")
    ap.add_argument("--out", required=True)
    ap.add_argument("--fixture")
    args = ap.parse_args()
    data = os.path.join(args.opencv_doc, "usr/share/doc/opencv-doc/examples/data")
    test, calib = os.path.join(args.out, "test"), os.path.join(args.out, "calib")
    motorcycle(test, args.skimage_data)
    for name in ("rubberwhale", "basketball"):
        a, b = (cv2.imread(os.path.join(data, f"{name}{i}.png")) for i in (1, 2))
        save(test, name, a, b)
    vtest = video_frames(os.path.join(data, "vtest.avi"), [300, 301])
    save(test, "vtest", *vtest)
    if args.fixture:
        for k, frame in enumerate(vtest, 1):
            cv2.imwrite(os.path.join(args.fixture, f"vtest_{k}.png"), frame[128:320, 160:416])
    for video, starts in (("tree.avi", (20, 50)), ("Megamind.avi", (100, 250))):
        frames = video_frames(os.path.join(data, video), sorted(s + k for s in starts for k in (0, 1)))
        for j, s in enumerate(starts):
            save(calib, f"{video.split('.')[0].lower()}{s:03d}", frames[2 * j], frames[2 * j + 1])
    print("wrote", sorted(os.listdir(test)), sorted(os.listdir(calib)))


if __name__ == "__main__":
    main()
