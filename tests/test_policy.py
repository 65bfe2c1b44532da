import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torch import distributions as D
from torch import nn
from torchrl.data import Bounded, Categorical, OneHot

from kernel_rl import (
    ActionSpace,
    ObservationNormalizer,
    RBFKernel,
    load_policy,
    make_kernel_actor,
    policy_of,
    predict,
    save_policy,
)

D_OBS = 3
SPECS = {
    "sigmoid": OneHot(2, dtype=torch.int64),
    "sigmoid_int": Categorical(2),
    "softmax": OneHot(4, dtype=torch.int64),
    "softmax_int": Categorical(4),
    "gaussian": Bounded(low=torch.tensor([-2.0, 0.0]), high=torch.tensor([2.0, 1.0]), shape=(2,)),
}
SPECS["gaussian_state"] = SPECS["gaussian"]  # the log-std a second output of f per dimension


def filled_actor(name, parametric=None, n=20):
    actor = make_kernel_actor(
        SPECS[name],
        D_OBS,
        RBFKernel(0.8),
        capacity=32,
        normalizer=ObservationNormalizer(
            torch.tensor([0.5, 0.0, -1.0]), torch.tensor([2.0, 1.0, 0.5])
        ),
        parametric=parametric,
        init_log_std=-0.3,
        state_log_std=name == "gaussian_state",
    )
    f = policy_of(actor).function
    coefficients = torch.randn(n, f.output_dim)
    if name == "gaussian_state":  # a moderate log-std (float32 samples short of the bounds)
        coefficients[:, 2:] *= 0.2
    f.add_(torch.randn(n, D_OBS), coefficients)
    return actor


def by_hand(name, actor, obs, action):
    """log mu(u | y) from torch.distributions and the RKHS sum written out."""
    pol = policy_of(actor)
    f = pol.function
    z = (obs - pol.module.normalizer.loc) / pol.module.normalizer.scale
    K = f.kernel(z, f.active_centres)
    fz = K @ f.active_coefficients
    if pol.parametric is not None:
        fz = fz + pol.parametric(z)
    if name.startswith("sigmoid"):
        u = action.argmax(-1) if action.ndim == 2 else action
        return D.Bernoulli(logits=fz[:, 0]).log_prob(u.float())
    if name.startswith("softmax"):
        u = action.argmax(-1) if action.ndim == 2 else action
        return D.Categorical(logits=fz).log_prob(u)
    low, high = torch.tensor([-2.0, 0.0]), torch.tensor([2.0, 1.0])
    c = pol.module.mean_bound  # the pre-tanh mean is c tanh(f / c)
    log_std = pol.module.log_std.expand_as(fz[:, :2])
    if name == "gaussian_state":  # f = (means, g): log sigma = b + 2 tanh(g / 2)
        fz, g = fz[:, :2], fz[:, 2:]
        log_std = log_std + 2 * torch.tanh(g / 2)
    base = D.Normal(c * torch.tanh(fz / c), log_std.exp())
    squash = [D.TanhTransform(), D.AffineTransform((high + low) / 2, (high - low) / 2)]
    return D.TransformedDistribution(base, squash).log_prob(action).sum(-1)


@pytest.mark.parametrize("name", SPECS)
@pytest.mark.parametrize("parametric", [False, True])
def test_log_prob_matches_torch_distributions(name, parametric):
    head_dim = {"sigmoid": 1, "softmax": 4, "gaussian": 2}[name.split("_")[0]]
    head_dim *= 2 if name == "gaussian_state" else 1
    param = nn.Linear(D_OBS, head_dim) if parametric else None
    actor = filled_actor(name, param)
    obs = torch.randn(64, D_OBS)
    td = actor(TensorDict({"observation": obs}, [64]))
    action = td["action"]
    assert SPECS[name].is_in(action[0])
    expected = by_hand(name, actor, obs, action)
    # float32: near an action bound the tanh's log-Jacobian magnifies rounding
    tol = 1e-3 if name.startswith("gaussian") else 1e-4
    torch.testing.assert_close(td["action_log_prob"], expected, atol=tol, rtol=tol)
    torch.testing.assert_close(actor.get_dist(td).log_prob(action), expected, atol=tol, rtol=tol)


def test_empty_policy_is_uniform_and_sigmoid_is_one_function():
    actor = make_kernel_actor(OneHot(2), 2, RBFKernel(1.0))
    assert policy_of(actor).head == "sigmoid" and policy_of(actor).function.output_dim == 1
    td = actor(TensorDict({"observation": torch.randn(5, 2)}, [5]))
    torch.testing.assert_close(td["action_log_prob"], torch.full((5,), np.log(0.5)))


@pytest.mark.parametrize("name", SPECS)
@pytest.mark.parametrize("deterministic", [True, False])
def test_save_load_predict_identical(tmp_path, name, deterministic):
    actor = filled_actor(name)
    path = save_policy(actor, tmp_path / "policy.pt")
    loaded = load_policy(path)
    obs = np.random.default_rng(0).normal(size=(50, D_OBS)).astype(np.float32)
    torch.manual_seed(1)
    a = predict(actor, obs, deterministic=deterministic)
    torch.manual_seed(1)
    b = predict(loaded, obs, deterministic=deterministic)
    np.testing.assert_array_equal(a, b)
    one = predict(loaded, obs[0])
    if name.startswith("gaussian"):
        assert isinstance(one, np.ndarray) and one.shape == (2,)
        assert (a >= np.array([-2, 0])).all() and (a <= np.array([2, 1])).all()
    else:
        assert isinstance(one, int) and a.dtype == np.int64 and a.shape == (50,)


@pytest.mark.parametrize("name", SPECS)
def test_predict_on_an_empty_batch_gives_an_empty_action_batch(name):
    """[0, d] in, [0] (discrete) or [0, n] (box) out, of the dtype a full batch has."""
    actor = filled_actor(name)
    full = predict(actor, np.zeros((3, D_OBS), np.float32))
    empty = predict(actor, np.zeros((0, D_OBS), np.float32))
    assert isinstance(empty, np.ndarray)
    assert empty.shape == (0, *full.shape[1:]) and empty.dtype == full.dtype


def test_semi_parametric_needs_its_module(tmp_path):
    actor = filled_actor("softmax", nn.Linear(D_OBS, 4))
    path = save_policy(actor, tmp_path / "p.pt")
    with pytest.raises(ValueError, match="parametric"):
        load_policy(path)
    loaded = load_policy(path, parametric=nn.Linear(D_OBS, 4))
    obs = np.zeros((3, D_OBS), np.float32)
    np.testing.assert_array_equal(predict(actor, obs), predict(loaded, obs))


def test_a_parametric_part_given_by_its_widths_is_rebuilt_on_load(tmp_path):
    """parametric=[8] (train.py's policy.parametric_hidden): the MLP parametric_mlp builds, its
    last layer zero (the policy starts as f alone), its widths in the file: load_policy needs no
    module; [] is a linear map."""
    for hidden in ([8], []):
        actor = make_kernel_actor(SPECS["softmax"], D_OBS, RBFKernel(0.8), parametric=hidden)
        part = policy_of(actor).parametric
        assert len([m for m in part.modules() if isinstance(m, nn.Linear)]) == len(hidden) + 1
        assert part[-1].weight.abs().sum() == 0
        with torch.no_grad():
            part[-1].weight.normal_()  # as trained
        loaded = load_policy(save_policy(actor, tmp_path / "p.pt"))
        obs = np.random.default_rng(0).normal(size=(20, D_OBS)).astype(np.float32)
        np.testing.assert_array_equal(predict(actor, obs), predict(loaded, obs))
        torch.testing.assert_close(policy_of(loaded).parametric[-1].weight, part[-1].weight)


def test_load_never_unpickles_code(tmp_path):
    import pickle

    class Evil:
        def __reduce__(self):
            return (print, ("pwned",))

    path = tmp_path / "evil.pt"
    with open(path, "wb") as fh:
        pickle.dump({"format": "kernel_rl.policy/1", "x": Evil()}, fh)
    with pytest.raises(ValueError, match="would run code") as refused:
        load_policy(path)
    assert "weights_only" not in str(refused.value)  # no advice to disable the guard
    (tmp_path / "trunc.pt").write_bytes((tmp_path / "evil.pt").read_bytes()[:10])
    with pytest.raises(ValueError, match="is truncated"):
        load_policy(tmp_path / "trunc.pt")


def test_bad_policy_arguments():
    with pytest.raises(ValueError, match="head"):
        make_kernel_actor(OneHot(3), 2, RBFKernel(1.0), head="sigmoid")
    with pytest.raises(ValueError, match="head"):
        make_kernel_actor(OneHot(3), 2, RBFKernel(1.0), head="gaussian")
    with pytest.raises(ValueError, match="low"):
        ActionSpace("box", 1, (1.0,), (0.0,))
    with pytest.raises(ValueError, match="scale"):
        ObservationNormalizer(torch.zeros(2), torch.tensor([1.0, 0.0]))
    with pytest.raises(ValueError, match="observation"):
        predict(filled_actor("softmax"), np.zeros(5))


def test_the_policy_refuses_to_replace_its_parts_instead_of_ignoring_it():
    """``policy.function = g`` would register g as a stray child that the forward never reads:
    refused, while f changed in place is what the actor computes."""
    actor = filled_actor("softmax")
    pol = policy_of(actor)
    obs = TensorDict({"observation": torch.randn(5, D_OBS)}, [5])
    before = actor(obs.clone())["logits"]
    for name in ("function", "normalizer", "parametric", "head"):
        with pytest.raises(AttributeError, match="read-only"):
            setattr(pol, name, getattr(pol, name))
    assert not any(k.startswith("function.") for k in pol.state_dict())
    pol.function.copy_(pol.function.like())  # in place: the empty f, a uniform policy
    after = actor(obs.clone())["logits"]
    assert not torch.allclose(before, after)
    torch.testing.assert_close(after, torch.zeros_like(after))


def test_normalizer_from_bounds_maps_box_to_unit_cube():
    n = ObservationNormalizer.from_bounds(
        torch.tensor([-1.2, -0.07, -np.inf]), torch.tensor([0.6, 0.07, np.inf])
    )
    z = n(torch.tensor([[-1.2, -0.07, 5.0], [0.6, 0.07, -3.0]]))
    torch.testing.assert_close(z, torch.tensor([[-1.0, -1.0, 5.0], [1.0, 1.0, -3.0]]))


def test_unbounded_dimensions_are_fitted_once_from_data_and_saved(tmp_path):
    """``fit_unbounded``: the unbounded dimensions' mean maps to 0 and 2 standard deviations to
    +-1; the box's dimensions keep their map; a second fit changes nothing; the statistics
    travel with the policy file and ``predict`` uses them."""
    low, high = torch.tensor([-1.0, -np.inf, -np.inf]), torch.tensor([1.0, np.inf, np.inf])
    n = ObservationNormalizer.from_bounds(low, high, fit_unbounded=True)
    assert n.to_fit.tolist() == [False, True, True]
    y = torch.randn(5000, 3, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    y[:, 1] = 3.0 + 10.0 * y[:, 1]
    y[:, 2] = 7.0  # constant: scale 1
    assert n.fit_(y) and not n.fit_(y * 100)  # once
    z = n(y)
    assert abs(float(z[:, 1].mean())) < 1e-6 and float(z[:, 1].std()) == pytest.approx(0.5)
    torch.testing.assert_close(z[:, 0], y[:, 0].to(z.dtype))  # the box [-1, 1] maps to itself
    assert float(n.scale[2]) == 1.0 and float(n.loc[2]) == pytest.approx(7.0)
    actor = make_kernel_actor(Categorical(2), 3, RBFKernel(0.5), capacity=8, normalizer=n)
    policy_of(actor).function.add_(
        torch.tensor([[0.0, 0.5, 0.0], [0.0, -1.0, 0.0]]), torch.tensor([[3.0], [-3.0]])
    )
    save_policy(actor, tmp_path / "p.pt")
    loaded = policy_of(load_policy(tmp_path / "p.pt")).normalizer
    torch.testing.assert_close(loaded.loc, n.loc)
    torch.testing.assert_close(loaded.scale, n.scale)
    assert not loaded.to_fit.any()
    obs = torch.tensor([[0.0, 8.0, 7.0], [0.0, -20.0, 7.0]])  # z_1 = 0.5 (the kernel) or -1.15
    assert predict(load_policy(tmp_path / "p.pt"), obs).tolist() == [1, 0]


def test_gaussian_mean_bound_and_its_fisher():
    """mean_bound c: the pre-tanh mean is c tanh(f / c) (so a large f cannot saturate the
    squashing tanh), and the head's Fisher in f carries the chain rule: (1 - tanh^2(f/c))^2 / s^2."""
    from kernel_rl.objectives import HeadGeometry

    spec = Bounded(low=-2.0, high=2.0, shape=(1,))
    actor = make_kernel_actor(spec, 1, RBFKernel(0.5), capacity=4, dtype=torch.float64)
    policy = policy_of(actor)
    f = torch.tensor([[-30.0], [0.0], [1.0], [30.0]], dtype=torch.float64)
    loc, scale = policy.link(f)
    torch.testing.assert_close(loc, 3.0 * torch.tanh(f / 3.0))
    assert loc.abs().max() < 3.0
    fisher = HeadGeometry(actor).fisher(f)[:, 0, 0]
    expected = (1 - torch.tanh(f[:, 0] / 3.0) ** 2) ** 2 / scale[:, 0] ** 2
    torch.testing.assert_close(fisher, expected)
    unbounded = make_kernel_actor(spec, 1, RBFKernel(0.5), mean_bound=None, dtype=torch.float64)
    torch.testing.assert_close(policy_of(unbounded).link(f)[0], f)
    with pytest.raises(ValueError, match="mean_bound"):
        make_kernel_actor(spec, 1, RBFKernel(0.5), mean_bound=0.0)


def test_a_state_dependent_log_std_is_the_second_half_of_f_and_its_fisher():
    """state_log_std: f has 2A outputs, the means then g; log sigma(y) = b + s tanh(g(y) / s)
    about the learned offset b (f = 0: the state-independent policy), and the head's Fisher in
    f is block-diagonal: the mean's, and 2 (d log sigma / dg)^2 = 2 sech^4(g / s) for g."""
    from kernel_rl.objectives import HeadGeometry
    from kernel_rl.policy import LOG_STD_SPAN

    spec = Bounded(low=-1.0, high=1.0, shape=(1,))
    actor = make_kernel_actor(spec, 1, RBFKernel(0.5), capacity=4, init_log_std=-0.5,
                              mean_bound=None, state_log_std=True, dtype=torch.float64)  # fmt: skip
    policy = policy_of(actor)
    assert policy.state_log_std and policy.function.output_dim == 2
    assert policy.log_std.shape == (1,)
    f = torch.tensor([[0.0, 0.0], [0.5, -1.0], [-1.0, 3.0], [2.0, 40.0]], dtype=torch.float64)
    with torch.no_grad():
        loc, scale = policy.link(f)
    torch.testing.assert_close(loc, f[:, :1])
    log_std = -0.5 + LOG_STD_SPAN * torch.tanh(f[:, 1:] / LOG_STD_SPAN)
    torch.testing.assert_close(scale.log(), log_std)
    assert scale[0, 0] == pytest.approx(np.exp(-0.5)) and scale.log().max() <= -0.5 + LOG_STD_SPAN
    fisher = HeadGeometry(actor).fisher(f)
    sech2 = 1 - torch.tanh(f[:, 1] / LOG_STD_SPAN) ** 2
    torch.testing.assert_close(fisher[:, 0, 0], 1 / scale[:, 0] ** 2)
    torch.testing.assert_close(fisher[:, 1, 1], 2 * sech2**2)
    torch.testing.assert_close(fisher[:, 0, 1], torch.zeros(4, dtype=torch.float64))
    # the score in g (what every on-policy learner's functional gradient is made of)
    from kernel_rl.objectives import functional_gradient, score_terms

    policy.function.add_(torch.linspace(-1, 1, 4).unsqueeze(-1), f[:, :2] / 4)
    obs = torch.linspace(-1.5, 1.5, 9, dtype=torch.float64).unsqueeze(-1)
    action = torch.linspace(-0.9, 0.9, 9, dtype=torch.float64).unsqueeze(-1)
    terms = score_terms(actor, obs, action)
    score = functional_gradient(terms.log_prob.sum(), terms)
    m, g = terms.total[:, :1], terms.total[:, 1:]
    sigma = (-0.5 + LOG_STD_SPAN * torch.tanh(g / LOG_STD_SPAN)).exp()
    x = torch.atanh(action)  # the pre-tanh sample
    torch.testing.assert_close(score[:, :1], (x - m) / sigma**2)
    dlog_sigma = 1 - torch.tanh(g / LOG_STD_SPAN) ** 2
    torch.testing.assert_close(score[:, 1:], ((x - m) ** 2 / sigma**2 - 1) * dlog_sigma)
    with pytest.raises(ValueError, match="Gaussian head"):
        make_kernel_actor(OneHot(3), 1, RBFKernel(0.5), state_log_std=True)


def test_predict_refuses_non_finite_and_warns_once_outside_the_bounds():
    import warnings

    normalizer = ObservationNormalizer.from_bounds([-1.2, -0.07], [0.6, 0.07])
    actor = make_kernel_actor(Categorical(3), 2, RBFKernel(0.5), normalizer=normalizer)
    for bad in ([float("nan"), 0.0], [0.0, float("inf")]):
        with pytest.raises(ValueError, match="NaN or inf"):
            predict(actor, bad)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        predict(actor, [0.5, 0.06])  # inside: silent
    with pytest.warns(UserWarning, match="outside the env's declared bounds"):
        predict(actor, [5.0, 0.0])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        predict(actor, [5.0, 0.0])  # once per policy


@pytest.mark.parametrize(
    "corrupt, message",
    [
        (lambda r: r["config"].update(capacity=10**13), "capacity"),  # 80 TB before the fix
        (lambda r: r["config"].update(capacity=7), "shape"),  # buffers and config disagree
        (lambda r: r["state_dict"][_key(r, "coefficients")].fill_(float("nan")), "NaN or inf"),
        (lambda r: r["state_dict"][_key(r, "normalizer.scale")].fill_(0.0), "> 0"),
        (lambda r: r["config"].update(parametric=True, parametric_hidden=[0]), "widths"),
        (lambda r: r["config"].update(parametric_hidden="32"), "parametric_hidden"),
    ],
)
def test_a_corrupt_policy_file_is_refused_before_it_is_built(tmp_path, corrupt, message):
    from kernel_rl.policy_file import atomic_save, safe_load

    path = save_policy(filled_actor("softmax"), tmp_path / "policy.pt")
    record = safe_load(path)
    corrupt(record)
    atomic_save(record, path)
    with pytest.raises(ValueError, match=message):
        load_policy(path)


def _key(record, suffix):
    return next(k for k in record["state_dict"] if k.endswith(suffix))


def _data_member(path):
    """(offset, size) of the largest tensor member's bytes inside a torch archive."""
    import zipfile

    with zipfile.ZipFile(path) as archive:
        info = max((i for i in archive.infolist() if "/data/" in i.filename),
                   key=lambda i: i.file_size)  # fmt: skip
        with path.open("rb") as fh:  # the local header: 30 bytes, the name and the extra field
            fh.seek(info.header_offset + 26)
            n, m = int.from_bytes(fh.read(2), "little"), int.from_bytes(fh.read(2), "little")
        return info.header_offset + 30 + n + m, info.file_size


def test_a_flipped_byte_in_a_stored_tensor_is_refused_naming_the_file(tmp_path):
    """A file's tensors carry a checksum written with them: a byte flipped inside one (which
    torch's archive loads without a word) is refused; the untouched file loads."""
    path = save_policy(filled_actor("softmax"), tmp_path / "policy.pt")
    load_policy(path)
    offset, size = _data_member(path)
    data = bytearray(path.read_bytes())
    data[offset + size // 2] ^= 0x10
    path.write_bytes(bytes(data))
    with pytest.raises(ValueError, match=f"{path}.*checksum"):
        load_policy(path)


@pytest.mark.parametrize(
    "change",
    [
        lambda r: r["config"].__setitem__("capacity", r["config"]["capacity"] + 1),  # an int
        lambda r: r["config"].__setitem__("head", "sigmoid"),  # a string
        lambda r: r["config"].__setitem__("atol", 2.0),  # a float
        lambda r: r["config"].pop("atol"),  # a key gone
    ],
    ids=["int", "string", "float", "key removed"],
)
def test_a_changed_plain_value_is_refused_by_the_checksum(tmp_path, change):
    """The checksum covers a file's plain values (counters, config, strings) as well as its
    tensors: a changed one is refused (the unsigned digest of the tensors alone, which older
    files carry, still loads them)."""
    from kernel_rl.policy_file import CHECKSUM, checksum, safe_load

    path = save_policy(filled_actor("softmax"), tmp_path / "policy.pt")
    record = torch.load(path, weights_only=True)
    assert record[CHECKSUM].startswith("all:")
    change(record)
    torch.save(record, path)
    with pytest.raises(ValueError, match=f"{path}.*values do not match the checksum"):
        safe_load(path)
    record[CHECKSUM] = checksum({k: v for k, v in record.items() if k != CHECKSUM}, plain=False)
    torch.save(record, path)  # an older file's digest: the tensors only, the same tensors
    assert safe_load(path)["config"] == record["config"]


def test_only_regular_files_are_read_and_a_decompression_bomb_is_not_inflated(tmp_path):
    import os
    import zipfile

    from kernel_rl.policy_file import safe_load

    fifo = tmp_path / "fifo.pt"
    os.mkfifo(fifo)
    for target in (fifo, tmp_path):
        with pytest.raises(ValueError, match="not a regular file"):
            safe_load(target)
    bomb = tmp_path / "bomb.pt"  # 256 MiB of zeros in a few hundred kB
    with zipfile.ZipFile(bomb, "w", compression=zipfile.ZIP_DEFLATED) as archive:
        archive.writestr("archive/data.pkl", b"\0" * 2**28)
    with pytest.raises(ValueError, match="decompression bomb"):
        safe_load(bomb)
