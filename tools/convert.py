#!/usr/bin/env python3
"""Convert a CSFlow checkpoint into the csflow .safetensors model format.

    python tools/convert.py IN -o OUT.safetensors [--dtype f32|f16] [--note TEXT]

IN: official .pth (keys prefixed `module._model.`, `module.` or `_model.`), ptlflow Lightning .ckpt (`state_dict`
inside) or .safetensors with bare keys. All 203 keys and shapes of spec Appendix A are checked (the table is the
state_dict of tools/reference/csflow_ref.py, which is itself checked against the spec); the first missing, unexpected
or wrong-shape key is reported by name and the exit status is 1.

Output layout (written by hand, deterministic: same input -> same bytes):
  * header tensor entries in Appendix A order, bare keys;
  * float tensors in the chosen dtype (F32 or F16), `num_batches_tracked` as I64 scalars (shape []);
  * data section: the 21 I64 scalars first, then the float tensors in Appendix A order, so every tensor is aligned
    to its element size (the header is space-padded to a multiple of 8 bytes);
  * __metadata__: format=csflow, format_version=1, architecture=csflow, dtype, default_iters=12, source, [note],
    and the input file's own safetensors metadata as train.<key> (keys already starting with train. are kept as they
    are, so re-converting a csflow file does not nest prefixes).
"""

import argparse
import json
import os
import struct
import sys

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "reference"))

FORMAT_VERSION = "1"
DEFAULT_ITERS = "12"

_ST_DTYPES = {
    np.dtype("float32"): "F32",
    np.dtype("float16"): "F16",
    np.dtype("float64"): "F64",
    np.dtype("int64"): "I64",
    np.dtype("int32"): "I32",
    np.dtype("uint8"): "U8",
}


def write_safetensors(path, tensors, metadata):
    """Write {name: np.ndarray} (insertion order kept in the header) with str->str metadata.

    Data are laid out by decreasing element size (stable within a size), so each tensor is naturally aligned.
    """
    arrays = {}
    for name, arr in tensors.items():
        arr = np.array(arr, order="C", copy=True)  # (np.ascontiguousarray would turn 0-d into 1-d)
        if arr.dtype not in _ST_DTYPES:
            raise TypeError(f"{name}: unsupported dtype {arr.dtype}")
        arrays[name] = arr.astype(arr.dtype.newbyteorder("<"), copy=False)
    layout = sorted(arrays, key=lambda n: -arrays[n].dtype.itemsize)  # sorted() is stable
    offsets, pos = {}, 0
    for name in layout:
        nbytes = arrays[name].nbytes
        offsets[name] = (pos, pos + nbytes)
        pos += nbytes
    header = {"__metadata__": {str(k): str(v) for k, v in metadata.items()}}
    for name, arr in arrays.items():
        header[name] = {"dtype": _ST_DTYPES[arr.dtype], "shape": list(arr.shape), "data_offsets": list(offsets[name])}
    hbytes = json.dumps(header, separators=(",", ":"), ensure_ascii=True).encode("ascii")
    hbytes += b" " * ((-len(hbytes)) % 8)
    tmp = path + ".tmp"
    with open(tmp, "wb") as f:
        f.write(struct.pack("<Q", len(hbytes)))
        f.write(hbytes)
        for name in layout:
            f.write(arrays[name].tobytes(order="C"))
    os.replace(tmp, path)


def reference_table():
    """Ordered {bare key: (shape, is_int)} of the 203 official state_dict entries."""
    import torch
    from csflow_ref import CSFlow
    with torch.random.fork_rng():
        sd = CSFlow().state_dict()
    return {k: (tuple(v.shape), not v.is_floating_point()) for k, v in sd.items()}


def load_input(path):
    """Return (ordered {bare key: np.ndarray}, input safetensors metadata)."""
    from csflow_ref import read_state_dict
    state, meta = read_state_dict(path)
    out = {}
    for k, v in state.items():
        out[k] = v.detach().cpu().numpy() if hasattr(v, "detach") else np.asarray(v)
    return out, meta


def build_model_file(state, table, dtype, source, note=None, extra_meta=None):
    """Check `state` against `table` and return (tensors, metadata) ready for write_safetensors."""
    for k, (shape, _) in table.items():
        if k not in state:
            raise ValueError(f"missing key: {k}")
        if tuple(state[k].shape) != shape:
            raise ValueError(f"wrong shape for {k}: {list(state[k].shape)}, expected {list(shape)}")
    for k in state:
        if k not in table:
            raise ValueError(f"unexpected key: {k}")
    np_dtype = {"f32": np.float32, "f16": np.float16}[dtype]
    tensors = {}
    for k, (shape, is_int) in table.items():
        v = np.asarray(state[k])
        if is_int:
            tensors[k] = v.astype(np.int64).reshape(shape)
        else:
            if not np.all(np.isfinite(v)):
                raise ValueError(f"non-finite values in {k}")
            cast = v.astype(np.float32).astype(np_dtype)
            if not np.all(np.isfinite(cast)):
                raise ValueError(f"{k} overflows {dtype}")
            tensors[k] = cast.reshape(shape)
    meta = {
        "format": "csflow",
        "format_version": FORMAT_VERSION,
        "architecture": "csflow",
        "dtype": dtype,
        "default_iters": DEFAULT_ITERS,
        "source": source,
    }
    if note:
        meta["note"] = note
    extra_meta = dict(extra_meta or {})
    if extra_meta.get("format") == "csflow":  # re-converting one of our own files: keep its history, once
        for k in ("format", "format_version", "architecture", "dtype", "default_iters"):
            extra_meta.pop(k, None)
    for k in sorted(extra_meta):
        meta[k if k.startswith("train.") else "train." + k] = str(extra_meta[k])
    return tensors, meta


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("input", help=".pth, .ckpt or .safetensors checkpoint")
    ap.add_argument("-o", "--output", required=True, help="output .safetensors")
    ap.add_argument("--dtype", choices=["f32", "f16"], default="f32")
    ap.add_argument("--note", default=None, help="free text stored as metadata 'note'")
    args = ap.parse_args(argv)
    try:
        state, in_meta = load_input(args.input)
        tensors, meta = build_model_file(state, reference_table(), args.dtype, os.path.basename(args.input),
                                         args.note, in_meta)
    except (ValueError, OSError) as e:
        print(f"error: {args.input}: {e}", file=sys.stderr)
        return 1
    write_safetensors(args.output, tensors, meta)
    size = os.path.getsize(args.output)
    print(f"wrote {args.output}: {len(tensors)} tensors, {args.dtype}, {size:,} bytes")
    return 0


if __name__ == "__main__":
    sys.exit(main())
