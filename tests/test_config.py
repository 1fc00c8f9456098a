import pytest

from mrslam.config import Config, load_config
from mrslam.errors import ConfigError


def test_defaults_reproduce_paper():
    c = Config()
    assert c.vo.n_features == 2000 and c.place_recognition.scheme == "dii"
    assert c.place_recognition.top_k == 1 and c.place_recognition.vocab_k == 10
    assert c.place_recognition.vocab_levels == 6 and c.revisits.match_window_s == 2.0


def test_file_then_overrides(tmp_path):
    f = tmp_path / "c.toml"
    f.write_text('[vo]\nn_features = 1500\n[place_recognition]\nscheme = "query_all"\n')
    c = load_config(f, ["vo.n_features=1000", "backend.pcm=false"])
    assert c.vo.n_features == 1000 and c.place_recognition.scheme == "query_all" and c.backend.pcm is False


def test_roundtrip_toml(tmp_path):
    c = load_config(None, ["net.query_timeout_s=0.25", "place_recognition.vocabulary=/a \"b\""])
    c.save(tmp_path / "r.toml")
    assert load_config(tmp_path / "r.toml") == c


@pytest.mark.parametrize("text,msg", [
    ("[vo]\nn_feature = 3\n", "unknown key vo.n_feature"),
    ("[voo]\nx = 3\n", "unknown section"),
    ("[vo]\nn_features = 'many'\n", "expected an integer"),
    ("[vo]\nn_features = 5\n", "outside"),
    ('[place_recognition]\nscheme = "gossip"\n', "not one of"),
    ("[vo\n", "not valid TOML"),
])
def test_bad_config_names_file_and_key(tmp_path, text, msg):
    f = tmp_path / "bad.toml"
    f.write_text(text)
    with pytest.raises(ConfigError, match=msg) as e:
        load_config(f)
    assert "bad.toml" in str(e.value)


def test_bad_override():
    with pytest.raises(ConfigError, match="override"):
        load_config(None, ["vo.n_features"])


def test_every_config_key_is_read_somewhere():
    """A key nothing reads is a promise the code does not keep: each one must be read by code outside the
    config module, as ``<section>.<key>`` or through an alias of its section (``b = cfg.backend``: ``b.pcm``);
    keys with a specific name (``n_features``, ``min_disparity``) may be read from any object (the VO receives
    its section as ``cfg``)."""
    import dataclasses
    import re
    from pathlib import Path

    from mrslam.config import Config

    root = Path(__file__).resolve().parents[1]
    src = "\n".join(p.read_text() for pkg in ("mrslam", "place_recognition", "backend")
                    for p in (root / pkg).rglob("*.py") if p.name != "config.py")
    unread = []
    for sec in dataclasses.fields(Config):
        aliases = {sec.name} | set(re.findall(rf"\b(\w+) = [\w.]*\.{sec.name}\b\s*$", src, re.M))
        for f in dataclasses.fields(getattr(Config(), sec.name)):
            names = "|".join(sorted(aliases))
            if re.search(rf"\b(?:{names})\.{f.name}\b", src):
                continue
            if "_" in f.name and re.search(rf"\.{f.name}\b", src):
                continue
            unread.append(f"{sec.name}.{f.name}")
    assert not unread, f"config keys nothing reads: {unread}"
