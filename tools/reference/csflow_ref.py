"""PyTorch reference implementation of CSFlow, written from the csflow-network spec.

The module tree reproduces the official state_dict exactly (203 bare keys, spec Appendix A, same order), and the
forward pass follows spec section 3 step by step, in float32, so that the released checkpoints load strictly and the
Rust engine can be checked against this file.

Public interface (also used by the training code):
    CSFlow()                                      the network (one architecture, no options)
    CSFlow.forward(image1, image2, iters=12, flow_init=None, test_mode=False)
    InputPadder(shape, mode='sintel')             replicate padding to a multiple of 8 (spec 3.2)
    load_weights(model, path)                     .safetensors / official .pth / ptlflow .ckpt, strict
    freeze_batchnorm(model)                       put every BatchNorm into eval mode (spec 2.5)
"""

import math
import os

import torch
import torch.nn as nn
import torch.nn.functional as F

HIDDEN_DIM = 128
CONTEXT_DIM = 128
CORR_LEVELS = 4
CORR_RADIUS = 4
NUM_PARAMETERS = 5_604_672  # distinct trainable parameters (spec 2.3)
NUM_STATE_KEYS = 203


# --------------------------------------------------------------------------------------------------------------------
# Encoders (spec 3.4)
# --------------------------------------------------------------------------------------------------------------------

def make_norm(kind, channels):
    if kind == "instance":
        # no affine, no running statistics -> contributes no state_dict keys
        return nn.InstanceNorm2d(channels)
    if kind == "batch":
        return nn.BatchNorm2d(channels)
    raise ValueError(kind)


class ResidualBlock(nn.Module):
    """conv3x3-norm-ReLU, conv3x3-norm-ReLU, plus (optionally strided 1x1 conv + norm) shortcut, ReLU after sum."""

    def __init__(self, in_ch, out_ch, norm, stride=1):
        super().__init__()
        # registration order matters for the state_dict: conv1, conv2, norm1, norm2, norm3, downsample
        self.conv1 = nn.Conv2d(in_ch, out_ch, kernel_size=3, padding=1, stride=stride)
        self.conv2 = nn.Conv2d(out_ch, out_ch, kernel_size=3, padding=1)
        self.norm1 = make_norm(norm, out_ch)
        self.norm2 = make_norm(norm, out_ch)
        if stride != 1:
            self.norm3 = make_norm(norm, out_ch)
            # the SAME norm object is registered a second time as downsample.1 (duplicate state_dict entries)
            self.downsample = nn.Sequential(nn.Conv2d(in_ch, out_ch, kernel_size=1, stride=stride), self.norm3)
        else:
            self.downsample = None

    def forward(self, x):
        y = F.relu(self.norm1(self.conv1(x)))
        y = F.relu(self.norm2(self.conv2(y)))
        shortcut = x if self.downsample is None else self.downsample(x)
        return F.relu(shortcut + y)


class BasicEncoder(nn.Module):
    """7x7/2 stem, three stages of two residual blocks (64, 96/2, 128/2), 1x1 head to 256 channels (1/8 res)."""

    def __init__(self, output_dim=256, norm="instance"):
        super().__init__()
        self.norm1 = make_norm(norm, 64)  # registered before conv1 (cnet.norm1.* keys come first)
        self.conv1 = nn.Conv2d(3, 64, kernel_size=7, stride=2, padding=3)
        self.layer1 = nn.Sequential(ResidualBlock(64, 64, norm, 1), ResidualBlock(64, 64, norm, 1))
        self.layer2 = nn.Sequential(ResidualBlock(64, 96, norm, 2), ResidualBlock(96, 96, norm, 1))
        self.layer3 = nn.Sequential(ResidualBlock(96, 128, norm, 2), ResidualBlock(128, 128, norm, 1))
        self.conv2 = nn.Conv2d(128, output_dim, kernel_size=1)
        # initialisation as in the official encoder (only matters for training from scratch)
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
            elif isinstance(m, nn.BatchNorm2d):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)

    def forward(self, x):
        x = F.relu(self.norm1(self.conv1(x)))
        x = self.layer3(self.layer2(self.layer1(x)))
        return self.conv2(x)  # no norm, no activation


# --------------------------------------------------------------------------------------------------------------------
# Cross Strip Correlation (spec 3.6)
# --------------------------------------------------------------------------------------------------------------------

class ConvBNReLU(nn.Module):
    def __init__(self, in_ch, out_ch):
        super().__init__()
        self.conv = nn.Conv2d(in_ch, out_ch, kernel_size=1, stride=1, padding=0, bias=False)
        self.bn = nn.BatchNorm2d(out_ch)

    def forward(self, x):
        return F.relu(self.bn(self.conv(x)))


class StripCrossCorrMap(nn.Module):
    """Returns the strip volume S [B,h,w,1,h,w] and the strip maps Sw [B,h,w,1,w], Sh [B,h,w,h,1]."""

    def __init__(self, in_ch=256, out_ch=256):
        super().__init__()
        self.conv1_1 = ConvBNReLU(in_ch, out_ch)  # vertical query   Qv (frame 1)
        self.conv1_2 = ConvBNReLU(in_ch, out_ch)  # horizontal query Qh (frame 1)
        self.conv2_1 = ConvBNReLU(in_ch, out_ch)  # vertical key     Kv (frame 2), pooled over H
        self.conv2_2 = ConvBNReLU(in_ch, out_ch)  # horizontal key   Kh (frame 2), pooled over W

    def forward(self, fmap1, fmap2):
        b, c, h, w = fmap1.shape
        qv = self.conv1_1(fmap1)
        qh = self.conv1_2(fmap1)
        kv = F.avg_pool2d(self.conv2_1(fmap2), kernel_size=(h, 1))  # [B,C,1,w]: mean over rows, one per column
        kh = F.avg_pool2d(self.conv2_2(fmap2), kernel_size=(1, w))  # [B,C,h,1]: mean over columns, one per row
        # no 1/sqrt(C) scaling on the strip correlations
        sw = torch.matmul(qv.reshape(b, c, h * w).transpose(1, 2), kv.reshape(b, c, w))  # [B, h*w, w]
        sh = torch.matmul(qh.reshape(b, c, h * w).transpose(1, 2), kh.reshape(b, c, h))  # [B, h*w, h]
        sw = sw.reshape(b, h, w, 1, w)
        sh = sh.reshape(b, h, w, h, 1)
        strip = (sw + sh).reshape(b, h, w, 1, h, w)  # broadcast sum S[y1,x1,y2,x2] = Sw[..,x2] + Sh[..,y2]
        return strip, sw, sh


def cri_initial_flow(sw, sh):
    """Correlation Regression Initialisation as the official code does it (spec 3.9).

    The softmaxes run over axes of length 1, so they are exactly 1: V0 is a plain sum of strip correlations.
    Channel 0 (u, x) comes from Sh summed over y2; channel 1 (v, y) from Sw summed over x2.
    """
    u0 = (F.softmax(sh, dim=4) * sh).sum(dim=(3, 4))  # [B,h,w]
    v0 = (F.softmax(sw, dim=3) * sw).sum(dim=(3, 4))  # [B,h,w]
    return torch.stack([u0, v0], dim=1)  # [B,2,h,w]


# --------------------------------------------------------------------------------------------------------------------
# 2-channel correlation pyramid and lookup (spec 3.7, 3.8)
# --------------------------------------------------------------------------------------------------------------------

def bilinear_sample(img, coords):
    """img [N,C,H,W], coords [N,...,2] in pixels (x, y); align_corners=True semantics, zero padding."""
    hgt, wid = img.shape[-2:]
    x, y = coords.split(1, dim=-1)
    x = 2 * x / (wid - 1) - 1
    y = 2 * y / (hgt - 1) - 1
    return F.grid_sample(img, torch.cat([x, y], dim=-1), mode="bilinear", padding_mode="zeros", align_corners=True)


class CorrPyramid:
    def __init__(self, fmap1, fmap2, strip, num_levels=CORR_LEVELS, radius=CORR_RADIUS):
        self.num_levels = num_levels
        self.radius = radius
        b, c, h, w = fmap1.shape
        allpairs = torch.matmul(fmap1.reshape(b, c, h * w).transpose(1, 2), fmap2.reshape(b, c, h * w))
        allpairs = allpairs.reshape(b, h, w, 1, h, w) / torch.sqrt(torch.tensor(c).float())
        vol = torch.cat([allpairs, strip], dim=3).reshape(b * h * w, 2, h, w)  # ch 0 all-pairs/16, ch 1 strip
        self.levels = [vol]
        for _ in range(num_levels - 1):
            vol = F.avg_pool2d(vol, kernel_size=2, stride=2)  # floor sizes
            self.levels.append(vol)

    def __call__(self, coords):
        """coords [B,2,h,w] -> [B, 648, h, w], channel = 162*l + 81*ch + 9*a + b (a: x offset, b: y offset)."""
        r = self.radius
        b, _, h, w = coords.shape
        centre = coords.permute(0, 2, 3, 1).reshape(b * h * w, 1, 1, 2)
        d = torch.arange(-r, r + 1, dtype=coords.dtype, device=coords.device)
        # delta[a, b] = (d[a], d[b]) added to (x, y): the first grid index offsets x, the second offsets y
        delta = torch.stack(torch.meshgrid(d, d, indexing="ij"), dim=-1).reshape(1, 2 * r + 1, 2 * r + 1, 2)
        out = []
        for lvl, vol in enumerate(self.levels):
            sampled = bilinear_sample(vol, centre / 2 ** lvl + delta)  # [b*h*w, 2, 9, 9]
            out.append(sampled.reshape(b, h, w, -1))
        return torch.cat(out, dim=-1).permute(0, 3, 1, 2).contiguous().float()


# --------------------------------------------------------------------------------------------------------------------
# Update block (spec 3.11)
# --------------------------------------------------------------------------------------------------------------------

class MotionEncoder(nn.Module):
    def __init__(self):
        super().__init__()
        corr_ch = CORR_LEVELS * 2 * (2 * CORR_RADIUS + 1) ** 2  # 648
        self.convc1 = nn.Conv2d(corr_ch, 256, 1, padding=0)
        self.convc2 = nn.Conv2d(256, 192, 3, padding=1)
        self.convf1 = nn.Conv2d(2, 128, 7, padding=3)
        self.convf2 = nn.Conv2d(128, 64, 3, padding=1)
        self.conv = nn.Conv2d(64 + 192, 128 - 2, 3, padding=1)

    def forward(self, flow, corr):
        c = F.relu(self.convc2(F.relu(self.convc1(corr))))
        f = F.relu(self.convf2(F.relu(self.convf1(flow))))
        m = F.relu(self.conv(torch.cat([c, f], dim=1)))
        return torch.cat([m, flow], dim=1)


class SepConvGRU(nn.Module):
    def __init__(self, hidden=HIDDEN_DIM, inp=256):
        super().__init__()
        n = hidden + inp
        self.convz1 = nn.Conv2d(n, hidden, (1, 5), padding=(0, 2))
        self.convr1 = nn.Conv2d(n, hidden, (1, 5), padding=(0, 2))
        self.convq1 = nn.Conv2d(n, hidden, (1, 5), padding=(0, 2))
        self.convz2 = nn.Conv2d(n, hidden, (5, 1), padding=(2, 0))
        self.convr2 = nn.Conv2d(n, hidden, (5, 1), padding=(2, 0))
        self.convq2 = nn.Conv2d(n, hidden, (5, 1), padding=(2, 0))

    @staticmethod
    def _step(h, x, convz, convr, convq):
        hx = torch.cat([h, x], dim=1)
        z = torch.sigmoid(convz(hx))
        r = torch.sigmoid(convr(hx))
        q = torch.tanh(convq(torch.cat([r * h, x], dim=1)))
        return (1 - z) * h + z * q

    def forward(self, h, x):
        h = self._step(h, x, self.convz1, self.convr1, self.convq1)  # horizontal (1x5) pass first
        h = self._step(h, x, self.convz2, self.convr2, self.convq2)  # then vertical (5x1)
        return h


class FlowHead(nn.Module):
    def __init__(self, hidden=HIDDEN_DIM, mid=256):
        super().__init__()
        self.conv1 = nn.Conv2d(hidden, mid, 3, padding=1)
        self.conv2 = nn.Conv2d(mid, 2, 3, padding=1)

    def forward(self, x):
        return self.conv2(F.relu(self.conv1(x)))


class UpdateBlock(nn.Module):
    def __init__(self, hidden=HIDDEN_DIM):
        super().__init__()
        self.encoder = MotionEncoder()
        self.gru = SepConvGRU(hidden, 128 + hidden)
        self.flow_head = FlowHead(hidden, 256)
        self.mask = nn.Sequential(nn.Conv2d(hidden, 256, 3, padding=1), nn.ReLU(inplace=True),
                                  nn.Conv2d(256, 64 * 9, 1, padding=0))

    def forward(self, net, inp, corr, flow, with_mask=True):
        motion = self.encoder(flow, corr)
        net = self.gru(net, torch.cat([inp, motion], dim=1))
        delta = self.flow_head(net)
        mask = 0.25 * self.mask(net) if with_mask else None
        return net, mask, delta


# --------------------------------------------------------------------------------------------------------------------
# Up-sampling (spec 3.12)
# --------------------------------------------------------------------------------------------------------------------

def convex_upsample(flow, mask):
    """flow [B,2,h,w], mask [B,576,h,w] (channel 64k + 8i + j) -> [B,2,8h,8w]."""
    b, _, h, w = flow.shape
    weights = torch.softmax(mask.reshape(b, 1, 9, 8, 8, h, w), dim=2)
    neigh = F.unfold(8 * flow, kernel_size=3, padding=1).reshape(b, 2, 9, 1, 1, h, w)  # zero padded 3x3
    up = (weights * neigh).sum(dim=2)  # [B,2,8(i),8(j),h,w]
    return up.permute(0, 1, 4, 2, 5, 3).reshape(b, 2, 8 * h, 8 * w)


def upflow8(flow):
    h, w = flow.shape[-2:]
    return 8 * F.interpolate(flow, size=(8 * h, 8 * w), mode="bilinear", align_corners=True)


def coords_grid(b, h, w, dtype, device):
    ys, xs = torch.meshgrid(torch.arange(h, device=device), torch.arange(w, device=device), indexing="ij")
    grid = torch.stack([xs, ys], dim=0).to(dtype)  # channel 0 = x (column), 1 = y (row)
    return grid[None].repeat(b, 1, 1, 1)


# --------------------------------------------------------------------------------------------------------------------
# The network
# --------------------------------------------------------------------------------------------------------------------

class CSFlow(nn.Module):
    def __init__(self):
        super().__init__()
        self.fnet = BasicEncoder(256, "instance")
        self.cnet = BasicEncoder(HIDDEN_DIM + CONTEXT_DIM, "batch")
        self.strip_corr_block_v2 = StripCrossCorrMap(256, 256)
        self.update_block = UpdateBlock(HIDDEN_DIM)

    def forward(self, image1, image2, iters=12, flow_init=None, test_mode=False):
        """image1, image2: [B,3,H,W] RGB in 0..255, H and W multiples of 8.

        test_mode=True  -> (flow_low [B,2,H/8,W/8] incl. V0, flow_up [B,2,H,W], v0 [B,2,H/8,W/8])
        test_mode=False -> list of iters+1 full-resolution flows: [upflow8(V0), one per iteration]
        """
        dtype = image1.dtype
        image1 = 2 * (image1 / 255.0) - 1.0
        image2 = 2 * (image2 / 255.0) - 1.0
        b = image1.shape[0]

        fmaps = self.fnet(torch.cat([image1, image2], dim=0))  # shared feature encoder, batch-concatenated
        fmap1, fmap2 = fmaps.to(dtype).split(b, dim=0)

        strip, sw, sh = self.strip_corr_block_v2(fmap1, fmap2)
        corr_fn = CorrPyramid(fmap1, fmap2, strip)

        ctx = self.cnet(image1)
        net, inp = torch.split(ctx, [HIDDEN_DIM, CONTEXT_DIM], dim=1)
        net = torch.tanh(net)
        inp = torch.relu(inp)

        _, _, h, w = fmap1.shape
        coords0 = coords_grid(b, h, w, dtype, image1.device)
        coords1 = coords_grid(b, h, w, dtype, image1.device)
        if flow_init is not None:
            coords1 = coords1 + flow_init  # warm start goes in before the CRI increment
        v0 = cri_initial_flow(sw, sh)
        coords1 = coords1 + v0

        predictions = [upflow8(v0)]
        flow_up = predictions[0]
        for itr in range(iters):
            coords1 = coords1.detach()
            corr = corr_fn(coords1).to(dtype)  # sampled at the pre-update coords
            flow = coords1 - coords0
            # The official code runs the mask head and upsampling every iteration; in test mode only the last
            # one is returned, so it is skipped before that (same outputs, less work for the timing baseline).
            upsample = not test_mode or itr == iters - 1
            net, mask, delta = self.update_block(net, inp, corr, flow, with_mask=upsample)
            coords1 = coords1 + delta
            if upsample:
                flow_up = convex_upsample(coords1 - coords0, mask)
                predictions.append(flow_up)

        if test_mode:
            return coords1 - coords0, flow_up, v0
        return predictions


# --------------------------------------------------------------------------------------------------------------------
# Padding (spec 3.2)
# --------------------------------------------------------------------------------------------------------------------

class InputPadder:
    """Replicate-pads [.., H, W] tensors to multiples of 8. 'sintel': rows split top/bottom (extra row at the bottom);
    'kitti': rows padded at the bottom only. Columns always split left/right with the extra column on the right."""

    def __init__(self, shape, mode="sintel"):
        self.ht, self.wd = shape[-2:]
        pad_ht = (-self.ht) % 8
        pad_wd = (-self.wd) % 8
        if mode == "sintel":
            self._pad = [pad_wd // 2, pad_wd - pad_wd // 2, pad_ht // 2, pad_ht - pad_ht // 2]
        elif mode == "kitti":
            self._pad = [pad_wd // 2, pad_wd - pad_wd // 2, 0, pad_ht]
        else:
            raise ValueError(f"unknown padding mode {mode!r}")

    def pad(self, *inputs):
        return [F.pad(x, self._pad, mode="replicate") for x in inputs]

    def unpad(self, x):
        ht, wd = x.shape[-2:]
        left, right, top, bottom = self._pad
        return x[..., top:ht - bottom, left:wd - right]


# --------------------------------------------------------------------------------------------------------------------
# Weights
# --------------------------------------------------------------------------------------------------------------------

def normalize_keys(state):
    """Strip a leading 'module.' and then a leading '_model.' from every key (spec 2.4)."""
    out = {}
    for k, v in state.items():
        if k.startswith("module."):
            k = k[len("module."):]
        if k.startswith("_model."):
            k = k[len("_model."):]
        out[k] = v
    return out


def read_state_dict(path):
    """Read a checkpoint into an ordered {bare key: tensor} dict (float tensors as stored) plus file metadata."""
    meta = {}
    if path.endswith(".safetensors"):
        from safetensors import safe_open
        state = {}
        with safe_open(path, framework="pt") as f:
            meta = dict(f.metadata() or {})
            # A csflow model file's `int8.` section is its quantization, not part of the network.
            for k in f.keys():
                if not k.startswith("int8."):
                    state[k] = f.get_tensor(k)
    else:
        try:
            obj = torch.load(path, map_location="cpu", weights_only=True)
        except Exception:
            # Lightning checkpoints may pickle extra objects (hyper-parameters); only use on trusted files
            obj = torch.load(path, map_location="cpu", weights_only=False)
        if isinstance(obj, dict) and "state_dict" in obj and isinstance(obj["state_dict"], dict):
            obj = obj["state_dict"]
        if not isinstance(obj, dict):
            raise ValueError(f"{path}: expected a state_dict, got {type(obj).__name__}")
        state = dict(obj)
    return normalize_keys(state), meta


def check_state_dict(state, reference):
    """Raise ValueError naming the first missing / unexpected / wrong-shape key."""
    for k, v in reference.items():
        if k not in state:
            raise ValueError(f"missing key: {k}")
        if tuple(state[k].shape) != tuple(v.shape):
            raise ValueError(f"wrong shape for {k}: {list(state[k].shape)}, expected {list(v.shape)}")
    for k in state:
        if k not in reference:
            raise ValueError(f"unexpected key: {k}")
    # the duplicated BatchNorm groups share one module: both copies must agree
    for k in reference:
        if ".downsample.1." in k:
            twin = k.replace(".downsample.1.", ".norm3.")
            if not torch.equal(state[k].float(), state[twin].float()):
                raise ValueError(f"{k} differs from {twin} (they are the same BatchNorm)")


def load_weights(model, path):
    """Load .safetensors (bare keys, f16/f32), official .pth (module./_model. prefixes) or ptlflow .ckpt, strictly."""
    state, _ = read_state_dict(path)
    ref = model.state_dict()
    check_state_dict(state, ref)
    converted = {}
    for k, v in state.items():
        converted[k] = v.to(torch.int64) if k.endswith("num_batches_tracked") else v.to(ref[k].dtype)
    model.load_state_dict(converted, strict=True)
    return model


def freeze_batchnorm(model):
    """Put every BatchNorm in eval mode (running stats used and not updated). Call again after model.train()."""
    for m in model.modules():
        if isinstance(m, nn.BatchNorm2d):
            m.eval()
    return model


def count_parameters(model):
    return sum(p.numel() for p in model.parameters())


# --------------------------------------------------------------------------------------------------------------------
# Self-test against the spec's verified facts:  python tools/reference/csflow_ref.py [SPEC.md]
# --------------------------------------------------------------------------------------------------------------------

def _spec_keys(spec_path):
    import re
    rows = []
    with open(spec_path) as f:
        for line in f:
            m = re.match(r"\| (\d+) \| `([^`]+)` \| (\[[^\]]*\])", line)
            if m:
                shape = [] if m.group(3) == "[]" else [int(s) for s in m.group(3)[1:-1].split(",")]
                rows.append((int(m.group(1)), m.group(2), shape))
    return rows


def _self_test(spec_path):
    torch.manual_seed(0)
    model = CSFlow().eval()
    sd = model.state_dict()
    n = count_parameters(model)
    print(f"state_dict keys: {len(sd)}, parameters: {n:,}")
    assert len(sd) == NUM_STATE_KEYS and n == NUM_PARAMETERS
    if spec_path and os.path.exists(spec_path):
        rows = _spec_keys(spec_path)
        assert [r[1] for r in rows] == list(sd.keys()), "key order differs from spec Appendix A"
        for _, k, shape in rows:
            assert list(sd[k].shape) == shape, k
        print("keys, order and shapes match spec Appendix A")
    assert sd["cnet.layer2.0.norm3.weight"].data_ptr() == sd["cnet.layer2.0.downsample.1.weight"].data_ptr()

    # pyramid sizes 16x20 -> 8x10 -> 4x5 -> 2x2
    f1 = torch.randn(1, 256, 16, 20)
    strip, sw, sh = model.strip_corr_block_v2(f1, torch.randn(1, 256, 16, 20))
    with torch.no_grad():
        pyr = CorrPyramid(f1, f1, strip)
    sizes = [tuple(v.shape[-2:]) for v in pyr.levels]
    print("pyramid sizes:", sizes)
    assert sizes == [(16, 20), (8, 10), (4, 5), (2, 2)]
    v0 = cri_initial_flow(sw, sh)
    assert (v0 >= 0).all()
    # closed form of CRI (spec 3.9): u0 = <Qh, sum Kh> / w, v0 = <Qv, sum Kv> / h
    f2 = torch.randn(1, 256, 16, 20)
    with torch.no_grad():
        _, sw, sh = model.strip_corr_block_v2(f1, f2)
        v0 = cri_initial_flow(sw, sh)
        blk = model.strip_corr_block_v2
        u_cf = (blk.conv1_2(f1) * blk.conv2_2(f2).sum(dim=(2, 3), keepdim=True)).sum(1) / 20
        v_cf = (blk.conv1_1(f1) * blk.conv2_1(f2).sum(dim=(2, 3), keepdim=True)).sum(1) / 16
    assert torch.allclose(v0[:, 0], u_cf, rtol=1e-4) and torch.allclose(v0[:, 1], v_cf, rtol=1e-4)
    with torch.no_grad():
        img1 = torch.rand(1, 3, 128, 160) * 255
        img2 = torch.rand(1, 3, 128, 160) * 255
        low, up, v0 = model(img1, img2, iters=2, test_mode=True)
        preds = model(img1, img2, iters=2)
    assert low.shape == (1, 2, 16, 20) and up.shape == (1, 2, 128, 160) and (v0 >= 0).all()
    assert len(preds) == 3 and torch.allclose(preds[-1], up)
    print(f"forward ok, |V0| max {v0.abs().max():.1f}, |flow_up| max {up.abs().max():.1f}")
    padder = InputPadder((1, 3, 131, 165), "sintel")
    (p,) = padder.pad(torch.zeros(1, 3, 131, 165))
    assert p.shape[-2:] == (136, 168) and padder._pad == [1, 2, 2, 3]
    assert padder.unpad(p).shape[-2:] == (131, 165)
    assert InputPadder((375, 1242), "kitti")._pad == [3, 3, 0, 1]
    print("self-test passed")


if __name__ == "__main__":
    import sys
    torch.set_num_threads(1)
    _self_test(sys.argv[1] if len(sys.argv) > 1 else "/work/shared/spec/csflow-network.md")
