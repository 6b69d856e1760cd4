"""gcq from Python: Grid-like Code Quantization on the same LibTorch as PyTorch.

    import torch, gcq

    q = gcq.GCQ(modules=8, n=16, groups=2)          # a torch.nn.Module, no parameters
    latents = torch.randn(4, 6, 8, q.dim, requires_grad=True)
    actions = torch.randint(0, q.action_map.num_actions, (4, 5))
    quantized, codes, loss = q(latents, actions)   # straight-through values, per-frame codes, beta * commitment
    (quantized.square().mean() + loss).backward()  # gradients reach the latents through the C++ op

    vq = gcq.VQ(dim=64, codes=512)                  # VQ-VAE and FSQ: the same call, learned or bounded codes
    quantized, indices, loss = vq(torch.randn(4, 6, 8, 64))

    gcq.train({"train": {"steps": 1200}}, "runs/maze")   # gcq train from Python; resume="auto" continues
    episodes = gcq.dataset({"data": {"name": "maze"}}).training()   # {'frames', 'actions', ...} tensors

    model = gcq.load("runs/maze")                   # a run folder of `gcq train`
    frames = model.predict(context, context_actions, future_actions)
    env = model.environment(); env.reset_pair(unseen=True, index=0)
    episode = model.plan(env)                        # {'success': ..., 'steps': ..., 'route': ...}

Options take the keys of gcq's config sections (docs/config.md) and are checked the same way;
errors are gcq.Error (a RuntimeError) with a one-line message.
"""
import json as _json

import torch  # first: the compiled module's tensors are PyTorch's

try:
    from . import _gcq
except ImportError as e:  # the source folder python/gcq on the path instead of the built one
    raise ImportError(
        "gcq's compiled module _gcq is missing next to this file: build gcq (scripts/setup.sh) and put "
        "build/python on PYTHONPATH (" + str(e) + ")") from None

__all__ = ["Error", "GCQ", "VQ", "FSQ", "Codebook", "ActionMap", "WorldModel", "Environment", "Planner", "load",
           "train", "dataset", "defaults", "resolve", "matchers", "quantizers", "recover_actions"]

Error = _gcq.Error
WorldModel = _gcq.WorldModel
Environment = _gcq.Environment
Planner = _gcq.Planner
matchers = _gcq.matchers
recover_actions = _gcq.recover_actions
quantizers = _gcq.quantizers


def defaults():
    """Every option's default, as a dict of config sections."""
    return _gcq.defaults()


def resolve(options=None):
    """The defaults with `options` (a dict of config sections) merged over them, checked."""
    return _gcq.resolve(_json.dumps(options or {}))


def _sections(cann=None, codebook=None, actions=None, quantizer=None, **flat):
    """Config sections from keyword arguments: the flat ones (n, resolution, groups, ...) go to
    the section they name; cann/codebook/actions/quantizer dicts give any other key."""
    where = {"n": ("cann", "n"), "a": ("cann", "a"), "resolution": ("codebook", "resolution"),
             "amplitude": ("codebook", "amplitude"), "peak": ("codebook", "peak"),
             "groups": ("actions", "groups"), "layout": ("actions", "layout"), "static": ("actions", "static"),
             "table": ("actions", "table"), "step": ("actions", "step"), "matcher": ("quantizer", "matcher")}
    out = {"cann": dict(cann or {}), "codebook": dict(codebook or {}), "actions": dict(actions or {}),
           "quantizer": dict(quantizer or {})}
    for key, value in flat.items():
        if key not in where:
            raise TypeError(f"gcq: unknown option {key!r}; expected one of {sorted(where)} or a section dict")
        if value is not None:
            section, name = where[key]
            out[section][name] = value
    return {k: v for k, v in out.items() if v}


def Codebook(**options):
    """The fixed bump codebook, K = (r N)^2 codes of D = N^2 neurons: Codebook(n=16, resolution=1)
    (and cann={...}, codebook={...} for any other key). codes (K, D), norms (K,), shifted(k, dt, dp)."""
    return _gcq.Codebook(_json.dumps(_sections(**options)))


def ActionMap(modules, **options):
    """Which modules each action moves, and how: ActionMap(modules=8, groups=2, static=0,
    layout="blocks", table="product", step=1) (actions={...} for the same keys as a dict).
    displacements() (A, M, 2); cumulative_shifts(actions (B, T-1), side) (B, T, M, 2)."""
    return _gcq.ActionMap(_json.dumps(_sections(**options)), int(modules))


class GCQ(torch.nn.Module):
    """The GCQ quantizer (method §4): a latent sequence (B, T, M, D) is matched against the
    action-shifted trajectories of the fixed bump codes in one step, and each frame gets its
    trajectory's code, straight through.

    modules: M, the vectors per frame. n, resolution: the codebook (D = n^2, K = (resolution n)^2).
    groups, static, layout, table, step: the action map (which modules each action moves, and how).
    matcher: the matching implementation ("auto" picks the fastest valid one; gcq.matchers()).
    beta: the commitment weight of the returned loss. cann/codebook/actions/quantizer: dicts of
    any other key of those sections.

    forward(latents, actions=None, context=0) -> (quantized, codes, loss):
      quantized (B, T, M, D) the codes' values, with the identity's gradient to the latents;
      codes (B, T, M) per-frame code indices; loss = beta * mean((latents - sg[quantized])^2).
      actions (B, T-1) integer ids (None for one-frame clips). context > 0 matches only the first
      `context` frames and moves the bumps on for the rest: open-loop prediction of codes.
    The base codes (B, M) of the last call are in .last_indices.
    """

    def __init__(self, modules, n=None, resolution=None, groups=None, static=None, layout=None, table=None,
                 step=None, matcher=None, beta=0.25, **sections):
        super().__init__()
        options = _sections(n=n, resolution=resolution, groups=groups, static=static, layout=layout, table=table,
                            step=step, matcher=matcher, **sections)
        self._impl = _gcq.Quantizer(_json.dumps(options), int(modules))
        self.beta = float(beta)
        self.modules_count = int(modules)
        self.register_buffer("codes", self._impl.codebook.codes, persistent=False)
        self.last_indices = None

    @property
    def codebook(self):
        return self._impl.codebook

    @property
    def action_map(self):
        return self._impl.action_map

    @property
    def dim(self):
        return self._impl.codebook.dim

    @property
    def codebook_size(self):
        return self._impl.codebook.size

    @property
    def config(self):
        """The resolved options (every section, defaults included)."""
        return self._impl.config

    def forward(self, latents, actions=None, context=0):
        quantized, codes, commitment, indices = self._impl.forward(latents, actions, int(context))
        self.last_indices = indices
        return quantized, codes, self.beta * commitment

    def decode(self, codes):
        """Per-frame code indices (..., M) -> their codes (..., M, D)."""
        return self._impl.decode(codes)

    def extra_repr(self):
        return (f"modules={self.modules_count}, dim={self.dim}, codebook_size={self.codebook_size}, "
                f"actions={self.action_map.num_actions}, matcher={self._impl.matcher!r}, beta={self.beta}")


class _Wrapped:
    """A compiled object with Python methods on top: what it does not define, the object does."""

    def __init__(self, impl):
        self._impl = impl

    def __getattr__(self, name):
        return getattr(self._impl, name)


class _RegistryQuantizer(torch.nn.Module):
    """A quantizer of gcq's C++ registry as a torch.nn.Module. Its parameters and buffers are
    the C++ module's own tensors (not copies), so a PyTorch optimizer trains what the C++
    forward reads, state_dict() and load_state_dict() see it, and .to() moves it."""

    def __init__(self, name, dim, options, beta):
        super().__init__()
        self._impl = _gcq.RegistryQuantizer(name, _json.dumps(options), int(dim))
        self.beta = float(beta)
        for kind, tensors in (("_parameters", self._impl.parameters()), ("_buffers", self._impl.buffers())):
            for path, tensor in tensors:
                owner = self
                *parents, leaf = path.split(".")
                for part in parents:  # "project_in.weight": a child module "project_in"
                    if part not in owner._modules:
                        owner._modules[part] = torch.nn.Module()
                    owner = owner._modules[part]
                # Straight into the dicts: nn.Parameter(tensor) would be a new tensor that the
                # C++ forward never reads, and its gradients would stay at zero.
                getattr(owner, kind)[leaf] = tensor
        self.train(True)

    def train(self, mode=True):
        super().train(mode)
        self._impl.train(bool(mode))
        return self

    def _apply(self, fn):
        # In place (tensor.data = ...), never new tensors: the C++ module keeps these.
        with torch.no_grad():
            for tensor in list(self.parameters()) + list(self.buffers()):
                tensor.data = fn(tensor)
                if tensor.grad is not None:
                    tensor.grad.data = fn(tensor.grad)
        return self

    @property
    def codebook_size(self):
        return self._impl.codebook_size

    @property
    def dim(self):
        return self._impl.dim

    def forward(self, latents, actions=None):
        """latents (B, T, M, D), or any (..., D) -> (quantized, indices, loss): the codes' values
        with the straight-through gradient, the code indices (B, T, M) (or (...)), and
        beta * commitment plus the codebook loss where the codebook learns by gradient."""
        if latents.dim() < 2 or latents.size(-1) != self.dim:
            raise Error(f"gcq.{self._impl.name}: expected latents (..., {self.dim}), got {tuple(latents.shape)}")
        shape = latents.shape
        x = latents if latents.dim() == 4 else latents.reshape(1, 1, -1, shape[-1])
        quantized, indices, commitment, codebook_loss = self._impl.quantize(x, actions)
        loss = self.beta * commitment + (codebook_loss if codebook_loss is not None else 0)
        if latents.dim() != 4:
            quantized, indices = quantized.reshape(shape), indices.reshape(shape[:-1])
        return quantized, indices, loss

    def decode(self, indices):
        """Code indices (...) -> their values (..., D)."""
        return self._impl.decode(indices)

    def extra_repr(self):
        return f"dim={self.dim}, codebook_size={self.codebook_size}, beta={self.beta}"


class VQ(_RegistryQuantizer):
    """VQ-VAE's quantizer (gcq's registry entry "vq", models/vq.h): each vector against a learned
    codebook of `codes` entries. ema: the codebook follows exponential moving averages of its
    latents (decay, epsilon) in training mode, else it learns from the codebook loss by gradient;
    kmeans_init: k-means on the first training batch; restart_every/restart_below: dead codes
    re-seeded from the batch; cosine: match on the unit sphere. vq={...}: the same keys as a dict.

    forward(latents, actions=None) -> (quantized, indices, loss), as gcq.GCQ (actions unused)."""

    def __init__(self, dim, codes=None, ema=None, decay=None, epsilon=None, kmeans_init=None, kmeans_iters=None,
                 restart_every=None, restart_below=None, cosine=None, beta=0.25, vq=None):
        keys = dict(codes=codes, ema=ema, decay=decay, epsilon=epsilon, kmeans_init=kmeans_init,
                    kmeans_iters=kmeans_iters, restart_every=restart_every, restart_below=restart_below, cosine=cosine)
        section = dict(vq or {}, **{k: v for k, v in keys.items() if v is not None})
        super().__init__("vq", dim, {"vq": section}, beta)

    @property
    def codebook(self):
        """The codebook (K, D) as matched (unit rows with cosine)."""
        return self.decode(torch.arange(self.codebook_size))


class FSQ(_RegistryQuantizer):
    """FSQ (registry entry "fsq", models/fsq.h): each of len(levels) dimensions bounded and
    rounded to its levels, K = their product, no codebook; latents of another width D are
    projected to the levels' dimensions and back by two learned linear maps.

    forward(latents, actions=None) -> (quantized, indices, loss) with loss 0, as gcq.GCQ."""

    def __init__(self, dim, levels=(8, 5, 5, 5), beta=0.25):
        text = levels if isinstance(levels, str) else ",".join(str(int(v)) for v in levels)
        super().__init__("fsq", dim, {"fsq": {"levels": text}}, beta)


def train(config, run_dir, resume=False, stop_at=0):
    """Trains the world model of `config` (a dict of config sections over the defaults, as
    gcq.resolve) into the run folder `run_dir`, as `gcq train --run run_dir` does: checkpoints,
    metrics.jsonl, samples. resume=True continues its checkpoint (the config must match);
    "auto" continues one when there is one, else starts. stop_at > 0 stops after that step with
    the checkpoint written (resume later for the rest); so does Ctrl-C, at the end of a step
    (KeyboardInterrupt). Returns a dict: step, loss, psnr, seconds, already_finished, resumed,
    run_dir."""
    mode = {False: "false", True: "true", "auto": "auto"}.get(resume)
    if mode is None:
        raise Error(f"gcq.train: resume must be False, True or 'auto', got {resume!r}")
    return _gcq.train(_json.dumps(config or {}), str(run_dir), mode, int(stop_at))


class _Dataset(_Wrapped):
    """A dataset of a config: training(), heldout(unseen=False, steps=0, episodes=0, draw=0) give
    episodes as a dict of tensors: frames (E, L, H, W, C) uint8, actions (E, L-1) int64
    (effective: a blocked move is a stay), state (E, L, S) (what the frame metrics read), intended
    (E, L-1) (the actions chosen, None when unknown)."""

    def training(self):
        return self._impl.training()

    def heldout(self, unseen=False, steps=0, episodes=0, draw=0):
        return self._impl.heldout(bool(unseen), int(steps), int(episodes), int(draw))

    def __repr__(self):
        return f"gcq.dataset({self._impl.name!r}, frames {tuple(self._impl.frame_shape)}, actions {self._impl.action_names})"


def dataset(config=None):
    """The dataset of `config` (config sections over the defaults; data.name picks it: maze,
    photo, shapes, mpi3d, episodes, fashion_mnist, ...), generated or read as gcq train would."""
    return _Dataset(_gcq.Dataset(_json.dumps(config or {})))


def load(run_dir, fitted_head=True, device="cpu"):
    """The world model of a run folder (`gcq train --run DIR`), in eval mode, on `device`
    ("cpu", "cuda" or "cuda:N"; a GPU needs gcq built against a CUDA LibTorch, docs/gpu.md).
    Results come back on the device of the tensors given.

    reconstruct(frames, actions), predict(context_frames, context_actions, future_actions,
    intended=False): frames (B, T, C, H, W) float in [0, 1], actions (B, T-1) integer ids.
    With GCQ codes also: encode, decode(codes), codes(observations (N, H, W, C) uint8),
    inverse(codes (T, M)) -> actions (T-1), environment(), plan(env, planner=None) and
    planner(name=None) for a planner driven step by step (start, decide, observe).
    planner=None is "model" (the model's move-validity head judges each move) when the run
    has a head, else "map" (routes on the code torus).
    """
    return _Loaded(_gcq.WorldModel(str(run_dir), bool(fitted_head), str(device)))


class _Loaded(_Wrapped):
    """A loaded run: the compiled WorldModel with Python defaults for the planner."""

    def __repr__(self):
        return f"gcq.WorldModel({self._impl.label} from {self._impl.run_dir!r})"

    def _planner_name(self, name):
        return name if name is not None else ("model" if self._impl.judges_moves else "map")

    def plan(self, environment, planner=None, max_steps=200, context=1, goal_read="frame"):
        """One episode from the environment's agent toward its goal observation, with the model
        reading codes from what the agent sees: a dict (success, stuck, steps, shortest,
        seconds_per_step, route)."""
        return self._impl.plan(environment, self._planner_name(planner), int(max_steps), int(context), goal_read)

    def planner(self, name=None, max_steps=200, context=1, goal_read="frame"):
        """A planner to drive from Python: start(observation, goal); then decide() -> action,
        until it returns .stay; after each action, observe(action, observation) (False: it gives up)."""
        return self._impl.planner(self._planner_name(name), int(max_steps), int(context), goal_read)
