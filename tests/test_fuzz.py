"""Every loader and the command line on damaged input (a seeded fuzz).

Each case ends in a ``ValueError`` (the command: exit status 2, one line on stderr and no
file written) — never another exception, never a half-read result. Byte-level damage
(truncation, flipped bytes, garbage appended) is drawn from a seeded generator; the
structural cases (wrong dtypes, object arrays, NaN, inf, wrong shapes, bad ids) are
listed one by one."""

import json

import jax
import numpy as np
import pytest

from levjax import baselines, cli, data, nn, policies

SEED = 20261217


def _demos():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(2, 12, 4))
    y = np.stack([np.cos(x[..., 3]), np.sin(x[..., 3])], -1)
    who = np.tile(np.repeat(np.arange(3, dtype=np.int32), 4), (2, 1))
    return data.Demonstrations(x, y, who, np.zeros_like(who))


@pytest.fixture(scope="module")
def files(tmp_path_factory, policy_data):
    root = tmp_path_factory.mktemp("good")
    out = {"demos": data.save(root / "demos.npz", _demos())}
    rng = np.random.default_rng(1)
    x, g = rng.normal(size=(30, 2)), np.repeat([5, 7, 9], 10)
    np.savez(root / "table.npz", x=x, y=np.sin(x[:, :1]), demonstrator=g)
    out["table"] = root / "table.npz"
    lines = ["demonstrator,x0,x1,y0"] + [
        f"d{i % 3},{a:.3f},{b:.3f},{a * b:.3f}" for i, (a, b) in enumerate(x)
    ]
    out["csv"] = root / "table.csv"
    out["csv"].write_text("\n".join(lines) + "\n")
    xs, ys, _ = policy_data
    fn, params = baselines.make_policy("knn", xs, ys)  # no training needed for a file
    card = policies.make_card("knn", "front", params, x=xs, y=ys, extra={"seed": 0})
    out["policy"] = policies.save(root / "policy.npz", fn, params, card)
    _, net = baselines.make_policy("bc", xs, ys, hidden=(4,), epochs=1)
    out["network"] = nn.save(root / "net.msgpack", net)
    return out


LOADERS = {
    "demos": [data.load, data.load_table],
    "table": [data.load_table],
    "csv": [data.load_table],
    "policy": [policies.load],
    "network": [nn.load],
}


def _damaged(raw: bytes, rng) -> bytes:
    kind = rng.integers(4)
    if kind == 0:  # truncated
        return raw[: int(rng.integers(0, len(raw)))]
    if kind == 1:  # a few flipped bytes
        b = bytearray(raw)
        for i in rng.integers(0, len(b), int(rng.integers(1, 6))):
            b[i] ^= int(rng.integers(1, 256))
        return bytes(b)
    if kind == 2:  # a zeroed stretch
        i = int(rng.integers(0, len(raw)))
        return raw[:i] + bytes(min(64, len(raw) - i)) + raw[i + 64 :]
    return raw + rng.bytes(int(rng.integers(1, 200)))  # garbage appended


@pytest.mark.parametrize("which", sorted(LOADERS))
def test_damaged_bytes_are_value_errors(which, files, tmp_path):
    rng = np.random.default_rng([SEED, sorted(LOADERS).index(which)])
    raw = files[which].read_bytes()
    for i in range(25):
        path = tmp_path / f"case{i}{files[which].suffix}"
        path.write_bytes(_damaged(raw, rng))
        for load in LOADERS[which]:
            try:
                load(path)  # some damage leaves a valid file (a CSV value changed)
            except ValueError:
                pass
            except Exception as err:  # noqa: BLE001 - the property under test
                pytest.fail(f"{load.__module__}.{load.__name__} on {which} case {i}: {err!r}")


def _table(tmp_path, name, **arrays):
    rng = np.random.default_rng(2)
    x = rng.normal(size=(12, 2))
    base = {"x": x, "y": np.sin(x[:, :1]), "demonstrator": np.repeat([0, 1, 2], 4)}
    base.update(arrays)
    base = {k: v for k, v in base.items() if v is not None}
    np.savez(tmp_path / name, **base)  # allow_pickle: object arrays are written pickled
    return tmp_path / name


TABLES = {
    "x object": dict(x=np.array([[1, "a"]] * 12, dtype=object)),
    "x strings": dict(x=np.array([["1", "2"]] * 12)),
    "x complex": dict(x=np.ones((12, 2), complex)),
    "x NaN": dict(x=np.full((12, 2), np.nan)),
    "y inf": dict(y=np.full((12, 1), np.inf)),
    "x 3-d": dict(x=np.ones((12, 2, 1))),
    "x 0-d": dict(x=np.float64(1.0)),
    "x no rows": dict(x=np.ones((0, 2)), y=np.ones((0, 1)), demonstrator=np.ones(0, int)),
    "y short": dict(y=np.ones((5, 1))),
    "ids object": dict(demonstrator=np.array([None] * 12, dtype=object)),
    "ids NaN": dict(demonstrator=np.r_[np.nan, np.ones(11)]),
    "ids blank": dict(demonstrator=np.array(["a"] * 6 + [" "] * 6)),
    "ids one": dict(demonstrator=np.zeros(12, int)),
    "ids 2-d": dict(demonstrator=np.zeros((12, 1), int)),
    "ids fractional": dict(demonstrator=np.r_[0.5, np.ones(11)]),
    "no x": dict(x=None),
}


@pytest.mark.parametrize("case", sorted(TABLES))
def test_bad_tables_are_one_line_and_nothing_written(case, tmp_path, capsys):
    path = _table(tmp_path, "t.npz", **TABLES[case])
    with pytest.raises(ValueError):
        data.load_table(path)
    out = tmp_path / "lev.json"
    assert cli.main(["leverages", str(path), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("levjax: error:"), err
    assert not out.exists() and not out.with_suffix(".png").exists()


CSVS = {
    "no header": "",
    "ragged": "demonstrator,x0,y0\na,1,2\nb,1\n",
    "not a number": "demonstrator,x0,y0\na,1,x\nb,1,2\n",
    "blank id": "demonstrator,x0,y0\na,1,2\n,1,2\nb,2,3\n",
    "ids collide": "demonstrator,x0,y0\n1,1,2\n01,1,2\n2,2,3\n",
    "id too big": f"demonstrator,x0,y0\n{2**64},1,2\n1,1,2\n",
    "inf value": "demonstrator,x0,y0\na,inf,2\nb,1,2\n",
    "gap in columns": "demonstrator,x0,x2,y0\na,1,1,2\nb,1,1,2\n",
    "not UTF-8": b"demonstrator,x0,y0\n\xff\xfe,1,2\nb,1,2\n",
}


@pytest.mark.parametrize("case", sorted(CSVS))
def test_bad_csvs_are_one_line_and_nothing_written(case, tmp_path, capsys):
    path = tmp_path / "t.csv"
    text = CSVS[case]
    path.write_bytes(text if isinstance(text, bytes) else text.encode())
    with pytest.raises(ValueError):
        data.load_table(path)
    out = tmp_path / "lev.json"
    assert cli.main(["leverages", str(path), "--out", str(out)]) == 2
    assert capsys.readouterr().err.count("\n") == 1
    assert not out.exists()


def test_a_spreadsheets_csv_reads(tmp_path):
    """A byte-order mark and CRLF line endings, as spreadsheets write them."""
    path = tmp_path / "s.csv"
    path.write_bytes(b"\xef\xbb\xbfdemonstrator,x0,y0\r\na,0,1\r\na,1,2\r\nb,0.5,0.2\r\n")
    table = data.load_table(path)
    assert table.labels.tolist() == ["a", "b"] and table.x.shape == (3, 1)


BAD_ARGS = {
    "--grid even": ["--grid", "4"],
    "--grid 1": ["--grid", "1"],
    "--max-points 0": ["--max-points", "0"],
    "--steps 0": ["--steps", "0"],
    "--random-features odd": ["--random-features", "3"],
    "max-points below the demonstrators": ["--max-points", "2"],
}


@pytest.mark.parametrize("case", sorted(BAD_ARGS))
def test_bad_options_fail_before_any_work(case, files, tmp_path, capsys):
    out = tmp_path / "lev.json"
    args = ["leverages", str(files["table"]), "--out", str(out), *BAD_ARGS[case]]
    assert cli.main(args) == 2
    assert capsys.readouterr().err.count("\n") == 1
    assert not out.exists()


def test_output_paths_are_checked_first(files, tmp_path, capsys):
    (tmp_path / "o.png").mkdir()  # the histogram's path is a folder
    for out in (tmp_path / "o.json", tmp_path / "dir.json", tmp_path / "o.txt"):
        if out.name == "dir.json":
            out.mkdir()
        assert cli.main(["leverages", str(files["table"]), "--out", str(out)]) == 2
        assert capsys.readouterr().err.count("\n") == 1
    assert not (tmp_path / "o.json").exists()


EVAL_ARGS = {
    "--length inf": ["--length", "inf"],
    "--length nan": ["--length", "nan"],
    "--length 56": ["--length", "56"],
    "--length -1": ["--length", "-1"],
    "--runs 0": ["--runs", "0"],
    "--cars too many": ["--cars", "99"],
}


@pytest.mark.parametrize("case", sorted(EVAL_ARGS))
def test_evaluate_bad_options_are_one_line(case, files, capsys):
    assert cli.main(["evaluate", str(files["policy"]), *EVAL_ARGS[case]]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("levjax: error:"), err
    if "length" in case:
        assert "--length" in err


def test_evaluate_refuses_damaged_cards_in_one_line(files, tmp_path, capsys):
    with np.load(files["policy"]) as z:
        members = {k: z[k] for k in z.files}
    meta = json.loads(members["meta"].tobytes())
    rng = np.random.default_rng(SEED)
    junk = [None, [], {}, "x", -1, 1e308, float("nan"), [1], {"a": 1}, True]
    for i in range(20):  # a random field of the card replaced by junk
        m = json.loads(json.dumps(meta))
        card = m["card"]
        field = sorted(card)[int(rng.integers(len(card)))]
        card[field] = junk[int(rng.integers(len(junk)))]
        members["meta"] = np.frombuffer(json.dumps(m).encode(), np.uint8)
        path = tmp_path / f"p{i}.npz"
        np.savez(path, **members)
        try:
            policies.load(path)
        except ValueError:
            pass
        else:  # junk that happens to be valid there (e.g. extra = {})
            continue
        assert cli.main(["evaluate", str(path), "--json"]) == 2, field
        assert capsys.readouterr().err.count("\n") == 1


def test_fuzz_covers_every_loader():
    covered = {f"{f.__module__}.{f.__name__}" for fs in LOADERS.values() for f in fs}
    assert covered == {
        "levjax.data._files.load",
        "levjax.data._files.load_table",
        "levjax.policies._files.load",
        "levjax.nn._files.load",
    }
    assert jax.config.jax_enable_x64  # the suite's setting (the loaders do not need it)
