"""gcq from Python: Grid-like Code Quantization on the same LibTorch as PyTorch.

    import torch, gcq

    q = gcq.GCQ(modules=8, n=16, groups=2)          # a torch.nn.Module, no parameters
    latents = torch.randn(4, 6, 8, q.dim, requires_grad=True)
    actions = torch.randint(0, q.action_map.num_actions, (4, 5))
    quantized, codes, loss = q(latents, actions)   # straight-through values, per-frame codes, beta * commitment
    (quantized.square().mean() + loss).backward()  # gradients reach the latents through the C++ op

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

__all__ = ["Error", "GCQ", "Codebook", "ActionMap", "WorldModel", "Environment", "Planner", "load", "defaults",
           "resolve", "matchers", "recover_actions"]

Error = _gcq.Error
WorldModel = _gcq.WorldModel
Environment = _gcq.Environment
Planner = _gcq.Planner
matchers = _gcq.matchers
recover_actions = _gcq.recover_actions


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


class _Loaded:
    """A loaded run: the compiled WorldModel with Python defaults for the planner."""

    def __init__(self, impl):
        self._impl = impl

    def __getattr__(self, name):
        return getattr(self._impl, name)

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
