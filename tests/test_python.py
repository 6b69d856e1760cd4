#!/usr/bin/env python3
"""The Python module `gcq` as a user meets it, checked against the independent reference
(python/gcq_reference.py) and against its own C++ loops.

    test_python.py BUILD_PYTHON_DIR GCQ_PROGRAM WORKDIR

Exit 77 (skipped) when python3 cannot import torch or the module was not built.
"""
import glob
import json
import os
import shutil
import subprocess
import sys
import unittest

if len(sys.argv) != 4:
    print("usage: test_python.py BUILD_PYTHON_DIR GCQ_PROGRAM WORKDIR", file=sys.stderr)
    sys.exit(2)
BUILD_PYTHON, PROGRAM, WORK = sys.argv[1:4]
del sys.argv[1:]

try:
    import torch
except ImportError as e:
    print(f"test_python: skipped: python3 cannot import torch ({e}); install python3-torch")
    sys.exit(77)
if not glob.glob(os.path.join(BUILD_PYTHON, "gcq", "_gcq*.so")):
    print(f"test_python: skipped: the module is not built in {BUILD_PYTHON}/gcq (needs python3-dev and pybind11-dev)")
    sys.exit(77)
sys.path.insert(0, BUILD_PYTHON)
sys.path.insert(1, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "python"))
import gcq  # noqa: E402
import gcq_reference as ref  # noqa: E402

torch.set_num_threads(1)


def near_tie(latents, shifts, codes, norms, side, context, mine, theirs):
    """Whether every base index where the two differ is a near-tie of Eq. 8 (relative score gap
    below 1e-6 in float64): the two summation orders may split those either way."""
    for b, m in (mine != theirs).nonzero().tolist():
        a, o = (ref.base_score(latents, shifts, codes, norms, side, context, b, m, x[b, m].item())
                for x in (mine, theirs))
        if abs(a - o) > 1e-6 * max(abs(a), abs(o), 1e-12):
            return False
    return True


class Quantizer(unittest.TestCase):
    def setUp(self):
        torch.manual_seed(0)

    def test_the_codebook_is_the_references_bumps(self):
        for n, r in [(8, 1), (6, 2)]:
            cb = gcq.Codebook(n=n, resolution=r)
            codes, norms, side = ref.bump_codebook(gcq.resolve({"cann": {"n": n}, "codebook": {"resolution": r}}))
            self.assertEqual((cb.size, cb.dim, cb.side), (codes.shape[0], codes.shape[1], side))
            self.assertLess((cb.codes - codes).abs().max().item(), 1e-6)
            self.assertLess((cb.norms - norms).abs().max().item(), 1e-5)
            k = torch.arange(cb.size)
            self.assertTrue(torch.equal(cb.shifted(k, torch.tensor(1), torch.tensor(-2)), ref.shifted_index(k, 1, -2, side)))

    def test_the_action_maps_shifts_are_the_references(self):
        amap = gcq.ActionMap(modules=6, groups=2, static=2)
        self.assertEqual(amap.num_modules, 6)
        self.assertEqual(amap.module_group[:2], [-1, -1])
        self.assertEqual(amap.num_actions, 25)  # the product of two groups' five moves
        actions = torch.randint(0, amap.num_actions, (3, 7), dtype=torch.int32)
        mine = amap.cumulative_shifts(actions, 8)
        theirs = ref.cumulative_shifts(actions.long(), amap.displacements(), 8)
        self.assertTrue(torch.equal(mine, theirs))
        self.assertEqual(amap.displacements()[amap.stay].abs().sum().item(), 0)

    def clip(self, q, B=3, T=5, noise=0.05):
        """Latents near a random trajectory of codes, and its actions."""
        amap = q.action_map
        actions = torch.randint(0, amap.num_actions, (B, T - 1))
        shifts = amap.cumulative_shifts(actions, q.codebook.side)
        base = torch.randint(0, q.codebook_size, (B, q.modules_count))
        per_frame = ref.shifted_index(base[:, None], shifts[..., 0], shifts[..., 1], q.codebook.side)
        latents = q.codebook.codes[per_frame] + noise * torch.randn(B, T, q.modules_count, q.dim)
        return latents, actions, shifts

    def test_every_matcher_agrees_with_the_reference_and_the_gradient_is_straight_through(self):
        for matcher in gcq.matchers():
            q = gcq.GCQ(modules=6, n=8, groups=2, static=2, matcher=matcher, beta=0.3)
            latents, actions, shifts = self.clip(q)
            for context in (0, 2):
                x = latents.clone().requires_grad_(True)
                quantized, codes, loss = q(x, actions, context=context)
                rq, ri, rc, rcommit = ref.quantize(latents, shifts, q.codebook.codes, q.codebook.norms, q.codebook.side,
                                                   context)
                what = f"matcher {matcher}, context {context}"
                self.assertTrue(torch.equal(q.last_indices, ri), what)
                self.assertTrue(torch.equal(codes, rc), what)
                self.assertLess((quantized - rq).abs().max().item(), 1e-6, what)
                self.assertAlmostEqual(loss.item(), 0.3 * rcommit.item(), delta=1e-6 * max(1.0, loss.item()))
                # d/dx of sum(w * quantized) + beta * mean((x - sg[q])^2): w + 2 beta (x - q) / numel.
                w = torch.randn_like(quantized)
                ((w * quantized).sum() + loss).backward()
                expect = w + 2 * 0.3 * (latents - rq.detach()) / latents.numel()
                self.assertLess((x.grad - expect).abs().max().item(), 1e-6, what)
                self.assertTrue(torch.equal(q.decode(codes), q.codebook.codes[codes]), what)

    def test_one_frame_clips_need_no_actions(self):
        q = gcq.GCQ(modules=4, n=8, groups=1, static=2)
        latents, _, shifts = self.clip(q, T=1)
        _, codes, _ = q(latents)
        self.assertTrue(torch.equal(codes, ref.quantize(latents, shifts, q.codebook.codes, q.codebook.norms, 8)[2]))

    def test_it_trains_inside_a_torch_model(self):
        q = gcq.GCQ(modules=4, n=8, groups=1, static=2)
        enc, dec = torch.nn.Linear(16, 4 * q.dim), torch.nn.Linear(4 * q.dim, 16)
        x = torch.randn(2, 3, 16)
        actions = torch.randint(0, q.action_map.num_actions, (2, 2))
        quantized, _, loss = q(enc(x).view(2, 3, 4, q.dim), actions)
        (torch.nn.functional.mse_loss(dec(quantized.flatten(2)), x) + loss).backward()
        self.assertGreater(enc.weight.grad.abs().sum().item(), 0)  # through the straight-through op
        self.assertEqual(len(list(q.parameters())), 0)  # the codes are fixed
        self.assertIn("codebook_size=64", repr(q))

    def test_bad_input_is_a_one_line_error(self):
        q = gcq.GCQ(modules=4, n=8, groups=1, static=2)
        cases = [
            (lambda: q(torch.zeros(2, 3, 5, q.dim), torch.zeros(2, 2, dtype=torch.long)), "modules"),
            (lambda: q(torch.zeros(2, 3, 4, q.dim), torch.zeros(2, 2)), "integer action ids"),
            (lambda: q(torch.zeros(2, 3, 4, q.dim)), "actions are required"),
            (lambda: q(torch.zeros(2, 3, 4, q.dim), torch.full((2, 2), 99, dtype=torch.long)), "99"),
            (lambda: q(torch.full((2, 3, 4, q.dim), float("nan")), torch.zeros(2, 2, dtype=torch.long)), "NaN"),
            (lambda: gcq.GCQ(modules=4, cann={"nn": 3}), "cann.nn"),
            (lambda: gcq.GCQ(modules=4, n=1), "cann.n"),
            (lambda: q.decode(torch.tensor([[64]])), "[0, 64)"),
        ]
        for f, needle in cases:
            with self.assertRaises(gcq.Error) as e:
                f()
            message = str(e.exception)
            self.assertIn(needle, message)
            self.assertNotIn("\n", message.strip(), message)
        with self.assertRaises(TypeError):
            gcq.GCQ(modules=4, bogus=1)


def tiny_run():
    """A six-step maze run trained by the gcq program, and its export for the reference."""
    run = os.path.join(WORK, "run")
    shutil.rmtree(WORK, ignore_errors=True)
    os.makedirs(WORK)
    config = {"cann": {"n": 4},
              "data": {"cells": 3, "image": 16, "mazes": 2, "episodes_per_maze": 2, "steps": 10},
              "model": {"static_modules": 2, "moving_modules": 2, "width": 16, "depth": 1, "heads": 2},
              "train": {"steps": 6, "batch": 2, "clip": 4, "log_every": 1, "warmup": 2}}
    path = os.path.join(WORK, "config.json")
    with open(path, "w") as f:
        json.dump(config, f)
    for args in (["train", "--run", run, "--config", path], ["export", "--run", run, "--out", run + "/export.npz"]):
        done = subprocess.run([PROGRAM] + args + ["--threads", "1"], stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                              text=True)
        if done.returncode != 0:
            raise RuntimeError(f"gcq {args[0]} failed:\n{done.stdout}")
    return run


class WorldModel(unittest.TestCase):
    @classmethod
    def setUpClass(cls):
        cls.run_dir = tiny_run()
        cls.model = gcq.load(cls.run_dir)
        cls.ref = ref.load_model(cls.run_dir + "/export.npz").eval()

    def walk(self, env, steps, seed):
        """Observations (steps + 1, H, W, 3) uint8 of a random walk and its effective actions (steps,)."""
        g = torch.Generator().manual_seed(seed)
        stay, obs, actions = self.model.action_map.stay, [env.observation()], []
        for _ in range(steps):
            a = int(torch.randint(0, self.model.action_map.num_actions, (1,), generator=g))
            before = env.agent
            obs.append(env.step(a))
            actions.append(a if env.agent != before else stay)
        return torch.stack(obs), torch.tensor(actions)

    def clips(self, B=2, T=6):
        env = self.model.environment()
        frames, actions = [], []
        for b in range(B):
            env.reset_world(b)
            o, a = self.walk(env, T - 1, seed=b)
            frames.append(o.permute(0, 3, 1, 2).float() / 255)
            actions.append(a)
        return torch.stack(frames), torch.stack(actions)

    def test_prediction_and_reconstruction_are_the_references(self):
        m = self.model
        self.assertEqual((m.kind, m.label), ("gcq", "GCQ"))
        self.assertEqual(m.config["train"]["steps"], 6)
        frames, actions = self.clips()
        L = 3
        with torch.no_grad():
            theirs = self.ref(frames, actions, context=L)
            theirs_full = self.ref(frames, actions)
        shifts = ref.cumulative_shifts(actions, self.ref.displacements, self.ref.side)
        latents = m.encode(frames)
        self.assertLess((latents - theirs["latents"]).abs().max().item(), 1e-4)
        predicted = m.predict(frames[:, :L], actions[:, :L - 1], actions[:, L - 1:])
        reconstructed = m.reconstruct(frames, actions)
        self.assertEqual(tuple(predicted.shape), (2, 3, 3, 16, 16))
        # The codes agree up to near-ties of Eq. 8; the frames of clips whose codes agree agree.
        codes = m.codes((frames[:, 0] * 255).round().to(torch.uint8).permute(0, 2, 3, 1))
        self.assertEqual(tuple(codes.shape), (2, 4))
        with torch.no_grad():
            single = self.ref(frames[:, :1], actions[:, :0])
        self.assertTrue(torch.equal(codes, single["codes"][:, 0]) or near_tie(
            single["latents"], shifts[:, :1], self.ref.codes, self.ref.norms, self.ref.side, 0,
            codes, single["codes"][:, 0]))
        for out, want, context in ((predicted, theirs, L), (reconstructed, theirs_full, 0)):
            got_codes = self.model_codes(frames, actions, context)
            same = (got_codes == want["indices"]).all(1)
            self.assertTrue(bool(same.all()) or near_tie(want["latents"], shifts, self.ref.codes, self.ref.norms,
                                                        self.ref.side, context, got_codes, want["indices"]))
            ref_frames = want["frames"][:, L:] if context else want["frames"]
            self.assertTrue(bool(same.any()), "every clip's codes differ (near-ties)")
            self.assertLess((out[same] - ref_frames[same]).abs().max().item(), 1e-4)
        out = m.forward(frames, actions, context=L)
        # (to round-off: the straight-through values are s + (e - s), the batches differ in size)
        self.assertLess((out["frames"][:, L:] - predicted).abs().max().item(), 1e-5)
        self.assertLess((m.decode(out["codes"]) - out["frames"]).abs().max().item(), 1e-5)

    def test_inferred_actions_are_the_viterbi_search_written_out(self):
        # GCQ infers a clip's actions (data.actions none) by a Viterbi search over the moving
        # group's displacement on Eq. 8's scores, from frame 0's codes, one round of base codes
        # between two searches: written out here on the model's own latents.
        m = self.model
        frames, actions = self.clips()
        got = m.infer_actions(frames)
        self.assertEqual(tuple(got.shape), tuple(actions.shape))
        lat = m.encode(frames)
        codes, norms, side = self.ref.codes, self.ref.norms, self.ref.side
        c = lat @ codes.T - 0.5 * norms                          # (B, T, M, K)
        disp = self.ref.displacements                            # (A, M, 2)
        moving = [j for j in range(disp.shape[1]) if bool((disp[:, j] != 0).any())]
        moves = [tuple(int(v) for v in disp[a, moving[0]]) for a in range(disp.shape[0])]
        B, T = c.shape[:2]

        def at(k, d):  # code k shifted by d on the side x side lattice
            return ((k // side + d[0]) % side) * side + (k % side + d[1]) % side

        def frame(b, t, base, d):
            return sum(float(c[b, t, j, at(int(base[j]), d)]) for j in moving)

        def search(b, base):
            layer = {(0, 0): (frame(b, 0, base, (0, 0)), [])}
            for t in range(1, T):
                nxt = {}
                for d, (score, path) in layer.items():
                    for a, mv in enumerate(moves):
                        e = ((d[0] + mv[0]) % side, (d[1] + mv[1]) % side)
                        if e not in nxt or score > nxt[e][0]:
                            nxt[e] = (score, path + [a])
                layer = {e: (score + frame(b, t, base, e), path) for e, (score, path) in nxt.items()}
            return max(layer.values(), key=lambda v: v[0])[1]

        for b in range(B):
            base = c[b, 0].argmax(-1)
            path = search(b, base)
            d, ds = (0, 0), [(0, 0)]
            for a in path:
                d = ((d[0] + moves[a][0]) % side, (d[1] + moves[a][1]) % side)
                ds.append(d)
            base = base.clone()
            for j in moving:
                base[j] = max(range(side * side), key=lambda k: sum(float(c[b, t, j, at(k, ds[t])]) for t in range(T)))
            self.assertEqual(got[b].tolist(), search(b, base), f"clip {b}")

    def model_codes(self, frames, actions, context):
        return self.model.forward(frames, actions, context=context)["indices"]

    def test_inverse_modeling_recovers_the_actions_of_a_code_trajectory(self):
        m = self.model
        amap, cb = m.action_map, m.codebook
        actions = torch.tensor([[1, 2, 0, 3, 4, 4, 1]])
        shifts = amap.cumulative_shifts(actions, cb.side)[0]  # (T, M, 2)
        base = torch.randint(0, cb.size, (amap.num_modules,))
        codes = ref.shifted_index(base[None], shifts[..., 0], shifts[..., 1], cb.side)
        self.assertTrue(torch.equal(m.inverse(codes), actions[0]))
        self.assertTrue(torch.equal(gcq.recover_actions(cb, amap, codes), actions[0]))

    def test_planning_from_python_follows_the_same_route_as_the_cpp_loop(self):
        m = self.model
        env = m.environment()
        for index in range(3):
            env.reset_pair(False, index)
            start = env.agent
            episode = m.plan(env, planner="map", max_steps=30)
            self.assertEqual(episode["success"], env.agent == env.goal)
            self.assertEqual(episode["route"][0], start)
            # The same planner driven step by step from Python.
            env.reset_pair(False, index)
            planner = m.planner("map", max_steps=30)
            planner.start(env.observation(), env.goal_observation())
            route = [env.agent]
            for _ in range(30):
                a = planner.decide()
                if a == planner.stay:
                    break
                obs = env.step(a)
                route.append(env.agent)
                if not planner.observe(a, obs):
                    break
            self.assertEqual(route, episode["route"])

    def test_bad_runs_and_unsupported_requests_are_one_line_errors(self):
        with self.assertRaises(gcq.Error) as e:
            gcq.load(os.path.join(WORK, "no_such_run"))
        self.assertIn("no_such_run", str(e.exception))
        self.assertEqual(self.model.device, "cpu")
        with self.assertRaises(gcq.Error) as e:
            gcq.load(self.run_dir, device="tpu")
        self.assertEqual(str(e.exception), "[gcq.load device] expected cpu, cuda or cuda:N, got 'tpu'")
        if not torch.cuda.is_available():
            with self.assertRaises(gcq.Error) as e:
                gcq.load(self.run_dir, device="cuda")
            self.assertIn("without CUDA", str(e.exception))
        with self.assertRaises(gcq.Error) as e:
            self.model.planner("model")  # the tiny run has no move-validity head
        self.assertIn("gcq validity", str(e.exception))
        with self.assertRaises(gcq.Error) as e:
            self.model.predict(torch.zeros(1, 2, 3, 16, 16), torch.zeros(1, 1, dtype=torch.long),
                               torch.full((1, 2), 77, dtype=torch.long))
        self.assertNotIn("\n", str(e.exception).strip())
        self.assertEqual(self.model.planner().stay, self.model.action_map.stay)  # default: "map" without a head


def write_png(path, rgb):
    """An 8-bit RGB PNG of rgb, a (H, W, 3) uint8 tensor (no imaging library needed)."""
    import struct
    import zlib
    h, w, _ = rgb.shape
    rows = b"".join(b"\0" + bytes(rgb[y].flatten().tolist()) for y in range(h))

    def chunk(kind, data):
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    with open(path, "wb") as f:
        f.write(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0))
                + chunk(b"IDAT", zlib.compress(rows)) + chunk(b"IEND", b""))


class PhotoCharts(unittest.TestCase):
    """scripts/photo_charts.py on a tiny photo-world run: one line a moving module, offsets that
    cover every pose; a run of another world is refused in one line."""

    def test_it_reads_every_pose_of_a_tiny_run(self):
        maze_run = tiny_run()  # (it empties WORK first)
        work = os.path.join(WORK, "charts")
        photos = os.path.join(work, "photos")
        os.makedirs(photos)
        g = torch.Generator().manual_seed(3)
        for i in range(2):
            coarse = torch.rand(1, 3, 4, 5, generator=g) * 255
            img = torch.nn.functional.interpolate(coarse, size=(72, 96), mode="bilinear", align_corners=True)
            write_png(os.path.join(photos, f"p{i}.png"), img[0].permute(1, 2, 0).round().to(torch.uint8))
        config = {"data": {"name": "photo", "images": photos, "heldout_worlds": 1, "episodes_per_world": 2,
                           "positions": 3, "world": 64, "view": 12, "image": 16, "steps": 6},
                  "model": {"static_modules": 2, "moving_modules": 4, "width": 16, "depth": 1, "heads": 2},
                  "train": {"steps": 2, "batch": 2, "clip": 4, "log_every": 1, "warmup": 1}}
        path = os.path.join(work, "config.json")
        with open(path, "w") as f:
            json.dump(config, f)
        run = os.path.join(work, "run")
        done = subprocess.run([PROGRAM, "train", "--run", run, "--config", path, "--threads", "1"],
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        self.assertEqual(done.returncode, 0, done.stdout)
        script = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "scripts", "photo_charts.py")
        env = dict(os.environ, PYTHONPATH=BUILD_PYTHON)
        out = subprocess.run([sys.executable, script, run], stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                             text=True, env=env)
        self.assertEqual(out.returncode, 0, out.stdout)
        lines = [l for l in out.stdout.splitlines() if l.startswith("module ")]
        self.assertEqual([l.split(" (")[1].split(")")[0] for l in lines], ["position"] * 2 + ["heading"] * 2, out.stdout)
        for line in lines:  # each module's offsets, when all are listed, cover every pose
            shares = [float(x.split("%")[0]) for x in line.split(" at ")[1:]]
            if "more)" not in line:
                self.assertAlmostEqual(sum(shares), 100, delta=len(shares), msg=line)
        maze = subprocess.run([sys.executable, script, maze_run], stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                              text=True, env=env)
        self.assertNotEqual(maze.returncode, 0)
        self.assertIn("expected photo", maze.stdout)
        self.assertEqual(len(maze.stdout.strip().splitlines()), 1, maze.stdout)


def fsq_reference(z, levels):
    """FSQ's rounding written out (Mentzer et al.): z bounded by h tanh(z + atanh(off / h)) - off,
    h = (L - 1)(1 - 1e-3) / 2, off = 1/2 for even L; rounded; index sum (level + L // 2) basis."""
    half = torch.tensor([(L - 1) * (1 - 1e-3) / 2 for L in levels])
    off = torch.tensor([0.5 if L % 2 == 0 else 0.0 for L in levels])
    shift = torch.atanh(off / half)
    bounded = torch.tanh(z + shift) * half - off
    rounded = torch.round(bounded)
    width = torch.tensor([L // 2 for L in levels])
    basis = torch.tensor([1] + list(torch.cumprod(torch.tensor(levels[:-1]), 0)))
    return rounded / width, ((rounded.long() + width) * basis).sum(-1)


class RegistryQuantizers(unittest.TestCase):
    """gcq.VQ and gcq.FSQ: the registry's C++ quantizers ("vq", "fsq") as torch.nn.Modules,
    against the nearest code and FSQ's rounding written out here."""

    def setUp(self):
        torch.manual_seed(0)

    def test_vq_picks_the_nearest_code_and_its_loss_is_commitment_plus_codebook(self):
        vq = gcq.VQ(dim=8, codes=32, ema=False, kmeans_init=False, beta=0.5)
        self.assertEqual([n for n, _ in vq.named_parameters()], ["embed"])
        x = torch.randn(3, 4, 5, 8, requires_grad=True)
        quantized, indices, loss = vq(x)
        book = vq.embed.detach()
        want = torch.cdist(x.detach().reshape(-1, 8), book).argmin(1).reshape(3, 4, 5)
        self.assertTrue(torch.equal(indices, want))
        self.assertTrue(torch.allclose(quantized, book[want], atol=1e-6))
        mse = (x.detach() - book[want]).pow(2).mean()
        self.assertAlmostEqual(loss.item(), 0.5 * mse.item() + mse.item(), places=5)
        quantized.sum().backward()  # straight through: the identity's gradient
        self.assertTrue(torch.equal(x.grad, torch.ones_like(x)))
        self.assertTrue(torch.allclose(vq.decode(indices), quantized.detach(), atol=1e-6))
        # Any (..., D) latents, indices of their shape.
        q2, i2, _ = vq(x.detach().reshape(60, 8))
        self.assertEqual((tuple(q2.shape), tuple(i2.shape)), ((60, 8), (60,)))

    def test_a_pytorch_optimizer_trains_the_cpp_codebook(self):
        vq = gcq.VQ(dim=4, codes=8, ema=False, kmeans_init=False)
        x = torch.randn(64, 4)
        before = vq.embed.detach().clone()
        opt = torch.optim.Adam(vq.parameters(), lr=0.05)
        first = None
        for _ in range(40):
            _, _, loss = vq(x)
            first = first if first is not None else loss.item()
            opt.zero_grad()
            loss.backward()
            opt.step()
        self.assertLess(loss.item(), 0.7 * first)
        self.assertFalse(torch.equal(vq.embed.detach(), before))  # the tensor the C++ forward reads
        copy = gcq.VQ(dim=4, codes=8, ema=False, kmeans_init=False)
        copy.load_state_dict(vq.state_dict())
        self.assertTrue(torch.equal(copy(x)[1], vq(x)[1]))

    def test_vq_ema_updates_its_buffers_in_training_mode_only(self):
        vq = gcq.VQ(dim=4, codes=6, ema=True, kmeans_init=False, decay=0.8, restart_every=0)
        self.assertEqual([n for n, _ in vq.named_parameters()], [])
        x = torch.randn(40, 4)
        vq.eval()
        start = vq.embed.clone()
        vq(x)
        self.assertTrue(torch.equal(vq.embed, start))
        vq.train()
        _, index, _ = vq(x)
        counts = torch.bincount(index, minlength=6).float()
        sums = torch.zeros(6, 4).index_add_(0, index, x)
        size = 0.8 * torch.ones(6) + 0.2 * counts
        total = size.sum()
        smoothed = (size + 1e-5) / (total + 6 * 1e-5) * total
        want = (0.8 * start + 0.2 * sums) / smoothed.unsqueeze(1)
        self.assertTrue(torch.allclose(vq.embed, want, atol=1e-5), (vq.embed - want).abs().max())
        self.assertTrue(torch.allclose(vq.cluster_size, size, atol=1e-6))

    def test_fsq_is_the_rounding_written_out(self):
        levels = [8, 5, 5, 5]
        fsq = gcq.FSQ(dim=4, levels=levels)
        self.assertEqual(fsq.codebook_size, 1000)
        self.assertEqual(list(fsq.parameters()), [])
        z = (2 * torch.randn(2, 3, 7, 4)).requires_grad_()
        quantized, indices, loss = fsq(z)
        want_q, want_i = fsq_reference(z.detach(), levels)
        self.assertTrue(torch.equal(indices, want_i))
        self.assertTrue(torch.allclose(quantized, want_q, atol=1e-6))
        self.assertEqual(loss.item(), 0.0)
        self.assertTrue(torch.allclose(fsq.decode(indices), want_q, atol=1e-6))
        quantized.sum().backward()
        self.assertGreater(z.grad.abs().sum().item(), 0)  # through the bound, past the rounding
        # Another width: learned projections to the levels' dimensions and back.
        wide = gcq.FSQ(dim=6, levels=levels)
        self.assertEqual(sorted(n for n, _ in wide.named_parameters()),
                         ["project_in.bias", "project_in.weight", "project_out.bias", "project_out.weight"])

    def test_the_same_call_as_gcq(self):
        latents = torch.randn(2, 3, 4, 16)
        actions = torch.zeros(2, 2, dtype=torch.long)
        for q in (gcq.GCQ(modules=4, n=4), gcq.VQ(dim=16, codes=8), gcq.FSQ(dim=16)):
            quantized, indices, loss = q(latents, actions)
            self.assertEqual(tuple(quantized.shape), (2, 3, 4, 16))
            self.assertEqual(tuple(indices.shape), (2, 3, 4))
            self.assertEqual(loss.dim(), 0)
        self.assertEqual(gcq.quantizers(), ["gcq", "vq", "fsq"])

    def test_bad_options_and_latents_are_one_line_errors(self):
        for make, needle in ((lambda: gcq.VQ(dim=4, codes=1), "vq.codes"),
                             (lambda: gcq.FSQ(dim=4, levels="8,x"), "fsq.levels"),
                             (lambda: gcq.VQ(dim=4)(torch.randn(3, 5)), "expected latents (..., 4)")):
            with self.assertRaises(gcq.Error) as e:
                make()
            self.assertIn(needle, str(e.exception))
            self.assertNotIn("\n", str(e.exception).strip())


TINY = {"cann": {"n": 4},
        "data": {"cells": 3, "image": 16, "mazes": 2, "episodes_per_maze": 2, "steps": 10},
        "model": {"static_modules": 2, "moving_modules": 2, "width": 16, "depth": 1, "heads": 2},
        "train": {"batch": 2, "clip": 4, "log_every": 1, "warmup": 2, "checkpoint_every": 2}}


def losses(run):
    """The logged losses of a run folder, in order."""
    with open(os.path.join(run, "metrics.jsonl")) as f:
        return [json.loads(line)["loss"] for line in f if line.strip()]


def with_steps(steps):
    config = json.loads(json.dumps(TINY))
    config["train"]["steps"] = steps
    return config


class TrainingAndData(unittest.TestCase):
    """gcq.train and gcq.dataset: the program's training and data from Python."""

    def test_training_from_python_is_the_programs_and_resumes_to_the_uninterrupted_run(self):
        work = os.path.join(WORK, "train")
        shutil.rmtree(work, ignore_errors=True)
        os.makedirs(work)
        whole, program, part = (os.path.join(work, name) for name in ("whole", "program", "part"))
        r = gcq.train(with_steps(6), whole)
        self.assertEqual((r["step"], r["resumed"], r["already_finished"]), (6, False, False))
        path = os.path.join(work, "config.json")
        with open(path, "w") as f:
            json.dump(with_steps(6), f)
        done = subprocess.run([PROGRAM, "train", "--run", program, "--config", path, "--threads",
                               str(torch.get_num_threads())], stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                              text=True)
        self.assertEqual(done.returncode, 0, done.stdout)
        self.assertEqual(losses(whole), losses(program))  # the program's run, bit for bit
        # Stopped after step 3, then resumed: the uninterrupted run's losses.
        self.assertEqual(gcq.train(with_steps(6), part, stop_at=3)["step"], 3)
        resumed = gcq.train(with_steps(6), part, resume="auto")
        self.assertEqual((resumed["step"], resumed["resumed"]), (6, True))
        self.assertEqual(losses(part), losses(whole))
        # A folder with a checkpoint is never started over; "auto" finds it finished.
        with self.assertRaises(gcq.Error) as e:
            gcq.train(with_steps(6), whole)
        self.assertIn("already holds a checkpoint", str(e.exception))
        self.assertTrue(gcq.train(with_steps(6), whole, resume="auto")["already_finished"])
        with self.assertRaises(gcq.Error) as e:
            gcq.train(with_steps(7), whole, resume=True)  # another config
        self.assertIn("another config", str(e.exception))
        with self.assertRaises(gcq.Error):
            gcq.train(with_steps(6), whole, resume="maybe")

    def test_a_datasets_episodes_are_tensors(self):
        d = gcq.dataset(TINY)
        self.assertEqual(d.name, "maze")
        self.assertEqual(d.action_names, ["stay", "up", "down", "left", "right"])
        train = d.training()
        self.assertEqual(tuple(train["frames"].shape), (4, 10, 16, 16, 3))
        self.assertEqual(train["frames"].dtype, torch.uint8)
        self.assertEqual(tuple(train["actions"].shape), (4, 9))
        unseen = d.heldout(unseen=True, steps=5, episodes=3)
        self.assertEqual(tuple(unseen["frames"].shape), (3, 5, 16, 16, 3))
        # The same episodes the program trains on: gcq dataset writes them to a folder.
        folder = os.path.join(WORK, "maze_folder")
        shutil.rmtree(folder, ignore_errors=True)
        with open(os.path.join(WORK, "data.json"), "w") as f:
            json.dump({"data": TINY["data"]}, f)
        done = subprocess.run([PROGRAM, "dataset", "--config", os.path.join(WORK, "data.json"), "--out", folder],
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        self.assertEqual(done.returncode, 0, done.stdout)
        from_folder = gcq.dataset({"data": dict(TINY["data"], dir=folder)}).training()
        self.assertTrue(torch.equal(from_folder["frames"], train["frames"]))
        self.assertTrue(torch.equal(from_folder["actions"], train["actions"]))
        with self.assertRaises(gcq.Error) as e:
            gcq.dataset({"data": {"name": "nothing"}})
        self.assertIn("data.name", str(e.exception))


class DocsExample(unittest.TestCase):
    """docs/python.md's example, run as written (in a scratch folder)."""

    def test_the_example_runs(self):
        doc = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "docs", "python.md")
        with open(doc) as f:
            text = f.read()
        start = text.index("<!-- example -->")
        block = text[text.index("```python", start) + len("```python"):text.index("```", text.index("```python", start) + 9)]
        work = os.path.join(WORK, "example")
        shutil.rmtree(work, ignore_errors=True)
        os.makedirs(work)
        here = os.getcwd()
        os.chdir(work)
        try:
            exec(compile(block, "docs/python.md", "exec"), {})
        finally:
            os.chdir(here)


if __name__ == "__main__":
    result = unittest.main(exit=False, verbosity=2).result
    sys.exit(0 if result.wasSuccessful() else 1)
