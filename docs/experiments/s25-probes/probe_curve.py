"""Probe 3 (outside the product): held-out CNN_G-like top-1 against the number of training
shapes. The shipped caches' photo features (data/cache/features{,-generated}), a fraction of
each source's training instances kept (fixed draw); s23's heldout3/real3 'a' for measuring.
Usage: probe_curve.py STEPS SH3D_FRACTION GEN_FRACTION [seed]"""
import os, sys, time, numpy as np, torch, torch.nn as nn, torch.nn.functional as F
torch.set_num_threads(1)
steps, fs, fg = int(sys.argv[1]), float(sys.argv[2]), float(sys.argv[3]); seed = int(sys.argv[4]) if len(sys.argv) > 4 else 0
CATS = ["chair", "sofa", "diningtable", "bed"]; NB = 36
rng = np.random.default_rng(seed)
feats, vps, cats, nshapes = [], [], [], {}
for src, frac in (("features", fs), ("features-generated", fg)):
    for k, c in enumerate(CATS):
        z = np.load(f"data/cache/{src}/{c}.npz")
        inst = z["photo_instance"]; n = int(inst.max()) + 1
        keep = rng.permutation(n)[: max(1, int(round(frac * n)))] if frac > 0 else np.array([], int)
        m = np.isin(inst, keep)
        nshapes[(src, c)] = len(keep)
        feats.append(z["photo_feats"][m]); vps.append(z["photo_vp"][m]); cats.append(np.full(m.sum(), k))
X = torch.from_numpy(np.concatenate(feats)); VP = np.concatenate(vps); CAT = np.concatenate(cats)
print("photos", len(X), "shapes", nshapes, flush=True)
te = np.load(os.environ.get("PROBE_DIR", "probe") + "/heldout3.npz"); re = np.load(os.environ.get("PROBE_DIR", "probe") + "/real3.npz")
def labels(az):
    b = np.floor((az + 180) / 10).astype(int) % NB
    d = np.arange(NB)[None] - b[:, None]; d = (d + NB // 2) % NB - NB // 2
    s = np.exp(-0.5 * (d / 1.0) ** 2); return torch.from_numpy(s / s.sum(1, keepdims=True)).float()
class Head(nn.Module):
    def __init__(self, c=112, drop=0.3, fdrop=0.3):
        super().__init__()
        self.fdrop = nn.Dropout2d(fdrop)
        self.body = nn.Sequential(nn.Conv2d(c, 96, 1), nn.BatchNorm2d(96), nn.ReLU(), nn.Conv2d(96, 128, 3, 2, 1), nn.BatchNorm2d(128), nn.ReLU())
        self.fc = nn.Sequential(nn.Flatten(), nn.Linear(128 * 25, 384), nn.ReLU(), nn.Dropout(drop), nn.Linear(384, NB))
    def forward(self, x): return self.fc(self.body(self.fdrop(x)))
def errs(logits, vp, cat):
    centers = -180 + 10 * (logits.argmax(1).numpy() + 0.5)
    e = np.abs((centers - vp[:, 0] + 180) % 360 - 180)
    return np.where(cat == 2, np.minimum(e, 180 - e), e)
Y = labels(VP[:, 0]); XT = torch.from_numpy(te["a"].astype(np.float32)); XR = torch.from_numpy(re["a"].astype(np.float32))
torch.manual_seed(seed); head = Head()
opt = torch.optim.AdamW(head.parameters(), 1e-3, weight_decay=1e-4)
sched = torch.optim.lr_scheduler.OneCycleLR(opt, 1e-3, total_steps=steps, pct_start=0.1)
g = torch.Generator().manual_seed(seed); t0 = time.time()
for s in range(steps):
    head.train()
    i = torch.randint(0, len(X), (64,), generator=g)
    x, y = X[i].float(), Y[i]
    dx, dy = torch.randint(-1, 2, (2,), generator=g).tolist()
    x = torch.roll(x, (dy, dx), (2, 3))
    loss = -(y * F.log_softmax(head(x), 1)).sum(1).mean()
    opt.zero_grad(); loss.backward(); opt.step(); sched.step()
head.eval()
with torch.no_grad():
    l = torch.cat([head(XT[j:j+256]) for j in range(0, len(XT), 256)]); lr_ = head(XR)
e, er = errs(l, te["vp"], te["cat"]), errs(lr_, re["vp"], re["cat"])
per = " ".join(f"{c} {np.mean(e[te['cat']==k] < 30):.3f}" for k, c in enumerate(CATS))
print(f"sh3d {fs} gen {fg} seed {seed} ({time.time()-t0:.0f}s): heldout {np.mean(e<30):.3f} gross {np.mean(e>90):.3f} | {per} | real {int(np.sum(er<30))}", flush=True)
