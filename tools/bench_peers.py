#!/usr/bin/env python3
"""csflow against the runtimes an x86 user would pick instead, on the same weights, frames, size and threads, in one run.

    pip install -r tools/requirements-peers.txt      # once (PyTorch is ~3 GB)
    cargo build --release
    python tools/bench_peers.py [--sizes 436x1024x12:sintel 375x1242x24:kitti] [--threads 2] [--runs 3]
                                [--rounds 1] [--model models/csflow-default.safetensors] [--json peers.json]

Each runtime runs in its own process, one after another (never two at once, so that they do not share the cores):
csflow f32, f16 and int8 (`csflow bench`), PyTorch eager, ONNX Runtime, OpenVINO f32 and OpenVINO int8 (NNCF
post-training quantization of the same ONNX export, calibrated on csflow's calibration pairs, the README's
`csflow quantize` recipe, resized to the benchmark size because the export has a fixed shape). Every process
times padding + network + unpadding after one warm-up frame and reports the median and its peak RSS; the flows
of each quantized profile are compared with the same runtime's f32 flow (mean and 99th-percentile end-point
error). Prints a table per size and writes everything as JSON. Exports and the int8 IR are cached under --work.
"""

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(ROOT, "tools", "reference"))

PEERS = ["pytorch", "onnxruntime", "openvino-f32", "openvino-int8"]


def parse_size(text):
    dims, _, pad = text.partition(":")
    h, w, iters = (int(v) for v in dims.split("x"))
    return {"height": h, "width": w, "iters": iters, "pad": pad or "sintel"}


def size_name(s):
    return f"{s['height']}x{s['width']}-{s['iters']}it-{s['pad']}"


def peak_rss_bytes():
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024


def read_rgb(path, height, width):
    import cv2
    img = cv2.imread(path, cv2.IMREAD_COLOR)
    if img is None:
        raise SystemExit(f"cannot read {path}")
    img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    if img.shape[:2] != (height, width):
        img = cv2.resize(img, (width, height), interpolation=cv2.INTER_AREA)
    return img


def epe_stats(flow, ref):
    import numpy as np
    e = np.sqrt(((flow.astype(np.float64) - ref.astype(np.float64)) ** 2).sum(-1)).ravel()
    return {"epe_mean": float(e.mean()), "epe_p99": float(np.sort(e)[int(np.ceil(0.99 * e.size)) - 1])}


# ----------------------------------------------------------------------------------------------------------------------
# Worker side: one runtime, one size, in this process
# ----------------------------------------------------------------------------------------------------------------------

def frames_and_padder(a):
    """The two frames as NCHW float tensors, and the padder for them."""
    import torch
    from csflow_ref import InputPadder
    ims = [torch.from_numpy(read_rgb(f, a.height, a.width)).permute(2, 0, 1)[None].float().contiguous()
           for f in a.frames]
    return ims, InputPadder(ims[0].shape, mode=a.pad)


class Exported:
    """The reference network for one fixed padded size and iteration count, returning the full-size flow."""

    def __new__(cls, model, iters):
        import torch

        class Net(torch.nn.Module):
            def __init__(self):
                super().__init__()
                self.model = model

            def forward(self, image1, image2):
                return self.model(image1, image2, iters=iters, test_mode=True)[1]

        return Net().eval()


def reference_model(path):
    from csflow_ref import CSFlow, load_weights
    model = CSFlow().eval()
    load_weights(model, path)
    return model


def onnx_path(a):
    return os.path.join(a.work, f"csflow-{size_name(vars(a))}.onnx")


def ov_int8_path(a):
    return os.path.join(a.work, f"csflow-{size_name(vars(a))}-int8.xml")


def export_onnx(a):
    import torch
    out = onnx_path(a)
    if os.path.exists(out):
        return
    torch.set_num_threads(a.threads)
    ims, padder = frames_and_padder(a)
    x1, x2 = padder.pad(*ims)
    net = Exported(reference_model(a.model), a.iters)
    with torch.no_grad():
        torch.onnx.export(net, (x1, x2), out + ".part", input_names=["image1", "image2"], output_names=["flow"],
                          opset_version=17, dynamo=False)
    os.replace(out + ".part", out)


def calibration_pairs(a):
    pairs = []
    for item in a.calib:
        if "," in item:
            pairs.append(item.split(",", 1))
        else:
            names = sorted(os.path.join(item, n) for n in os.listdir(item) if n.lower().endswith(".png"))
            pairs += [names[i:i + 2] for i in range(0, len(names) - 1, 2)]
    return pairs


def quantize_openvino(a):
    import nncf
    import openvino as ov
    import torch
    from csflow_ref import InputPadder
    out = ov_int8_path(a)
    if os.path.exists(out):
        return
    items = []
    for f1, f2 in calibration_pairs(a):
        ims = [torch.from_numpy(read_rgb(f, a.height, a.width)).permute(2, 0, 1)[None].float() for f in (f1, f2)]
        p1, p2 = InputPadder(ims[0].shape, mode=a.pad).pad(*ims)
        items.append({"image1": p1.numpy(), "image2": p2.numpy()})
    model = ov.Core().read_model(onnx_path(a))
    quantized = nncf.quantize(model, nncf.Dataset(items), subset_size=len(items))
    ov.save_model(quantized, out)


def runner(a):
    """A function running the frame pair through the runtime: padding, network, unpadding; NCHW numpy out."""
    import numpy as np
    import torch
    torch.set_num_threads(a.threads)
    ims, padder = frames_and_padder(a)
    if a.worker == "pytorch":
        net = Exported(reference_model(a.model), a.iters)

        def run(x1, x2):
            with torch.no_grad():
                return net(torch.from_numpy(x1), torch.from_numpy(x2)).numpy()
    elif a.worker == "onnxruntime":
        import onnxruntime as ort
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = a.threads
        opts.inter_op_num_threads = 1
        opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        sess = ort.InferenceSession(onnx_path(a), opts, providers=["CPUExecutionProvider"])

        def run(x1, x2):
            return sess.run(None, {"image1": x1, "image2": x2})[0]
    else:
        import openvino as ov
        core = ov.Core()
        path = onnx_path(a) if a.worker == "openvino-f32" else ov_int8_path(a)
        config = {"PERFORMANCE_HINT": "LATENCY", "INFERENCE_NUM_THREADS": str(a.threads),
                  "INFERENCE_PRECISION_HINT": "f32"}
        request = core.compile_model(core.read_model(path), "CPU", config).create_infer_request()

        def run(x1, x2):
            request.infer({"image1": x1, "image2": x2})
            return np.array(request.get_output_tensor(0).data)

    def once():
        x1, x2 = padder.pad(*ims)
        return padder.unpad(torch.from_numpy(run(x1.numpy(), x2.numpy()))).numpy()
    return once


def worker(a):
    import numpy as np
    if a.worker == "export":
        export_onnx(a)
        return
    if a.worker == "quantize-openvino":
        quantize_openvino(a)
        return
    once = runner(a)
    once()
    times = []
    for _ in range(a.runs):
        t0 = time.perf_counter()
        flow = once()
        times.append(time.perf_counter() - t0)
    np.save(a.flow_out, flow[0].transpose(1, 2, 0))
    print(json.dumps({"median_s": statistics.median(times), "runs": times, "peak_rss_bytes": peak_rss_bytes()}))


# ----------------------------------------------------------------------------------------------------------------------
# Parent side
# ----------------------------------------------------------------------------------------------------------------------

def last_json(text):
    return json.loads([line for line in text.splitlines() if line.startswith("{")][-1])


def run_child(cmd):
    done = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
    if done.returncode != 0:
        tail = (done.stderr.strip().splitlines() or ["(no output)"])[-1]
        return None, tail
    return done.stdout, None


def measure_csflow(a, size, frames):
    exe = os.path.join(ROOT, "target", "release", "csflow")
    cmd = [exe, "bench", *frames, "--height", str(size["height"]), "--width", str(size["width"]),
           "--iters", str(size["iters"]), "--pad", size["pad"], "--threads", str(a.threads), "--runs", str(a.runs),
           "--precision", "f32,f16,int8", "--model", a.model]
    out, err = run_child(cmd)
    if err:
        return {"csflow": {"error": err}}
    print("\n".join(line for line in out.splitlines() if line.startswith("  ")), flush=True)
    rows = {}
    for p in last_json(out)["profiles"]:
        key = f"csflow-{p['precision']}"
        rows[key] = {k: p.get(k) for k in ("median_s", "runs", "peak_rss_bytes", "arena_bytes", "epe_mean",
                                           "epe_p99", "stages", "error")}
        if p["precision"] == "f32":
            rows[key].pop("epe_mean")
            rows[key].pop("epe_p99")
    return rows


def measure_peers(a, size, frames):
    import numpy as np
    base = [sys.executable, os.path.abspath(__file__), "--model", a.model, "--threads", str(a.threads),
            "--runs", str(a.runs), "--work", a.work, "--frames", *frames, "--calib", *a.calib,
            "--height", str(size["height"]), "--width", str(size["width"]), "--iters", str(size["iters"]),
            "--pad", size["pad"]]
    rows, flows = {}, {}
    for step in ("export", "quantize-openvino"):
        t0 = time.perf_counter()
        _, err = run_child(base + ["--worker", step])
        print(f"  {step}: {'failed: ' + err if err else 'done'} ({time.perf_counter() - t0:.0f} s)", flush=True)
    for peer in a.peers:
        flow_out = os.path.join(a.work, f"flow-{peer}-{size_name(size)}.npy")
        out, err = run_child(base + ["--worker", peer, "--flow-out", flow_out])
        if err:
            rows[peer] = {"error": err}
            continue
        rows[peer] = last_json(out)
        flows[peer] = np.load(flow_out)
        print(f"  {peer}: {rows[peer]['median_s']:.3f} s/frame", flush=True)
    if "openvino-int8" in flows and "openvino-f32" in flows:
        rows["openvino-int8"].update(epe_stats(flows["openvino-int8"], flows["openvino-f32"]))
    for peer in ("onnxruntime", "openvino-f32"):
        if peer in flows and "pytorch" in flows:
            rows[peer]["vs_pytorch"] = epe_stats(flows[peer], flows["pytorch"])
    return rows


def prepared_frames(a, size):
    """The frames resized once to the benchmark size, so that every runtime reads identical pixels."""
    import cv2
    paths = []
    for i, f in enumerate(a.frames):
        out = os.path.join(a.work, f"frame{i + 1}-{size['height']}x{size['width']}.png")
        cv2.imwrite(out, cv2.cvtColor(read_rgb(f, size["height"], size["width"]), cv2.COLOR_RGB2BGR))
        paths.append(out)
    return paths


def combine(rounds):
    """One row per runtime from several rounds: the median of the rounds' medians, each round's median
    (`round_medians`, in round order) and the largest peak RSS; the other fields from the first round."""
    out = {}
    for name in rounds[0]:
        done = [r[name] for r in rounds if r.get(name, {}).get("median_s") is not None]
        if not done:
            out[name] = rounds[0][name]
            continue
        row = dict(done[0])
        row["round_medians"] = [r["median_s"] for r in done]
        row["median_s"] = statistics.median(row["round_medians"])
        row["peak_rss_bytes"] = max(r["peak_rss_bytes"] for r in done)
        out[name] = row
    return out


def round_ratios(peer, row):
    """The peer's time over csflow's, round by round (only where both ran in every round)."""
    a, b = (peer or {}).get("round_medians", []), row.get("round_medians", [])
    return [x / y for x, y in zip(a, b)] if len(a) == len(b) > 1 else []


def print_table(size, rows):
    ov32 = rows.get("openvino-f32", {}).get("median_s")
    ov8 = rows.get("openvino-int8", {}).get("median_s")
    f32 = rows.get("csflow-f32", {}).get("median_s")
    print(f"\n{size['height']}x{size['width']}, {size['iters']} iterations, {size['pad']} padding:")
    print(f"{'runtime':<16}{'s/frame':>9}{'peak MiB':>10}{'EPE mean':>10}{'EPE p99':>9}  speed-up")
    for name, r in rows.items():
        if "error" in r and r.get("median_s") is None:
            print(f"{name:<16}error: {r['error']}")
            continue
        mean = r.get("epe_mean")
        p99 = r.get("epe_p99")
        peer = ov8 if name.endswith("int8") else ov32
        notes = []
        if peer and name.startswith("csflow"):
            peer_row = rows["openvino-int8" if name.endswith("int8") else "openvino-f32"]
            per_round = "".join(f" {x:.2f}" for x in round_ratios(peer_row, r))
            notes.append(f"x{peer / r['median_s']:.2f} vs OpenVINO {'int8' if name.endswith('int8') else 'f32'}"
                         + (f" (rounds:{per_round})" if per_round else ""))
        if "vs_pytorch" in r:
            notes.append(f"{r['vs_pytorch']['epe_mean']:.1e} px mean from PyTorch")
        if name == "csflow-f16" and f32:
            notes.append(f"x{f32 / r['median_s']:.2f} vs csflow f32")
        print(f"{name:<16}{r['median_s']:>9.3f}{r['peak_rss_bytes'] / 2**20:>10.0f}"
              f"{'' if mean is None else f'{mean:.4f}':>10}{'' if p99 is None else f'{p99:.3f}':>9}  {'; '.join(notes)}")
    print("EPE: against the same runtime's f32 flow; speed-up: the peer's s/frame over csflow's")


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", default=os.path.join(ROOT, "models", "csflow-default.safetensors"))
    ap.add_argument("--frames", nargs=2, default=[os.path.join(ROOT, "examples", f) for f in
                                                  ("frame1.png", "frame2.png")])
    ap.add_argument("--calib", nargs="+", default=[os.path.join(ROOT, "models", "calibration"),
                                                   os.path.join(ROOT, "examples", "frame1.png") + "," +
                                                   os.path.join(ROOT, "examples", "frame2.png")])
    ap.add_argument("--sizes", nargs="+", default=["436x1024x12:sintel", "375x1242x24:kitti"])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--rounds", type=int, default=1,
                    help="measure every runtime this many times, alternating which goes first; report the median "
                         "of the rounds and each round's ratio (a shared machine has slow spells of minutes)")
    ap.add_argument("--peers", nargs="*", default=PEERS, choices=PEERS)
    ap.add_argument("--work", default=os.path.join(ROOT, "target", "bench-peers"))
    ap.add_argument("--json", default=None, help="write the results here")
    # worker mode (internal)
    ap.add_argument("--worker", choices=PEERS + ["export", "quantize-openvino"], help=argparse.SUPPRESS)
    ap.add_argument("--height", type=int, help=argparse.SUPPRESS)
    ap.add_argument("--width", type=int, help=argparse.SUPPRESS)
    ap.add_argument("--iters", type=int, help=argparse.SUPPRESS)
    ap.add_argument("--pad", help=argparse.SUPPRESS)
    ap.add_argument("--flow-out", help=argparse.SUPPRESS)
    a = ap.parse_args()
    a.model = os.path.abspath(a.model)
    os.makedirs(a.work, exist_ok=True)
    if a.worker:
        return worker(a)
    results = {"threads": a.threads, "runs": a.runs, "rounds": a.rounds, "model": os.path.relpath(a.model, ROOT),
               "sizes": []}
    for text in a.sizes:
        size = parse_size(text)
        frames = prepared_frames(a, size)
        rounds = []
        for k in range(a.rounds):
            print(f"=== {size_name(size)}, round {k + 1} of {a.rounds}", flush=True)
            steps = [lambda: measure_csflow(a, size, frames), lambda: measure_peers(a, size, frames)]
            rows = {}
            for step in (steps if k % 2 == 0 else steps[::-1]):
                rows.update(step())
            rounds.append({name: rows[name] for name in sorted(rows, key=lambda n: not n.startswith("csflow"))})
        rows = combine(rounds)
        print_table(size, rows)
        results["sizes"].append({**size, "results": rows})
    if a.json:
        with open(a.json, "w") as f:
            json.dump(results, f, indent=1)


if __name__ == "__main__":
    main()
