"""Bearer tokens and roles: who may read what, and the token store's loaders."""

from __future__ import annotations

import httpx
import numpy as np
import pytest
from db_fixtures import ADMIN_TOKEN, AUTH, READER_TOKEN, RESPONDER_TOKEN, Populated, bearer, populate, serve

import services.db.auth as auth_mod
from services.common.config import ConfigError
from services.db.api import create_app
from services.db.auth import ROLES, AuthConfig, Principal, require, role_at_least
from services.db.engine import open_db


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    _, sessions = open_db(f"sqlite:///{tmp_path_factory.mktemp('db') / 'auth.sqlite'}")
    data = populate(sessions, "m1", 150, 600, seed=5)
    with serve(create_app(sessions, "m1", AUTH)) as url:
        yield url, data


def get(url: str, path: str, token: str | None = None, **kw) -> httpx.Response:
    return httpx.get(url + path, headers=bearer(token) if token else {}, **kw)


@pytest.mark.parametrize("path", ["/survivors", "/survivors/1", "/coverage", "/damage", "/alerts", "/uavs",
                                  "/models/x/latest"])
def test_missing_token_is_401_with_a_challenge(server, path):
    r = get(server[0], path)
    assert r.status_code == 401 and r.headers["WWW-Authenticate"] == "Bearer"
    assert "Authorization" in r.json()["detail"]


@pytest.mark.parametrize("header", ["Token " + READER_TOKEN, "Bearer", f"Bearer {READER_TOKEN} extra",
                                    "Basic dXNlcjpwYXNz", READER_TOKEN])
def test_malformed_authorization_is_401(server, header):
    r = httpx.get(server[0] + "/survivors", headers={"Authorization": header})
    assert r.status_code == 401 and r.headers["WWW-Authenticate"] == "Bearer" and "malformed" in r.json()["detail"]


@pytest.mark.parametrize("token", ["x" * 32, READER_TOKEN[:-1], READER_TOKEN + "0", READER_TOKEN.upper()])
def test_unknown_token_is_401(server, token):
    r = get(server[0], "/survivors", token)
    assert r.status_code == 401 and r.json()["detail"] == "invalid token"


def test_each_role_gets_exactly_its_rights(server):
    url, data = server
    alert = data.alerts[0]["id"]
    r = httpx.post(f"{url}/alerts/{alert}/ack", headers=bearer(READER_TOKEN))
    assert r.status_code == 403 and "'responder'" in r.json()["detail"]
    for call in (lambda h: httpx.put(url + "/models/m", content=b"x", headers=h),
                 lambda h: httpx.get(url + "/models/m/latest", headers=h),
                 lambda h: httpx.get(url + "/models/m/1/content", headers=h)):
        r = call(bearer(RESPONDER_TOKEN))
        assert r.status_code == 403 and "'admin'" in r.json()["detail"]
    assert httpx.post(f"{url}/alerts/{alert}/resolve", headers=bearer(RESPONDER_TOKEN)).status_code == 200
    assert httpx.put(url + "/models/m", content=b"x", headers=bearer(ADMIN_TOKEN)).status_code == 201
    for token in (READER_TOKEN, RESPONDER_TOKEN, ADMIN_TOKEN):  # higher roles include the reader's rights
        assert get(url, "/survivors", token).status_code == 200


def _stored(data: Populated, survivor_id: int) -> np.ndarray:
    return np.frombuffer(data.encodings[survivor_id], dtype="<f4")


def test_readers_never_see_encodings(server):
    url, data = server
    with_enc = [s["id"] for s in data.survivors if s["has_encoding"]]
    fingerprints = [repr(float(_stored(data, i)[0])) for i in with_enc]
    for token in (READER_TOKEN, RESPONDER_TOKEN, ADMIN_TOKEN):  # no list carries them, whoever asks
        r = get(url, "/survivors", token, params={"limit": 500})
        items = r.json()["items"]
        assert len(items) == len(data.survivors) and all(s["encoding"] is None for s in items)
        assert {s["id"] for s in items if s["has_encoding"]} == set(with_enc)
        assert not any(f in r.text for f in fingerprints)
    for token in (READER_TOKEN, RESPONDER_TOKEN):
        r = get(url, f"/survivors/{with_enc[0]}", token)
        assert r.json()["encoding"] is None and r.json()["has_encoding"] is True
        assert fingerprints[0] not in r.text
        r = get(url, f"/survivors/{with_enc[0]}", token, params={"include_encoding": "true"})
        assert r.status_code == 403 and "admin" in r.json()["detail"]


def test_admin_gets_the_stored_float32_encoding(server):
    url, data = server
    sid = next(s["id"] for s in data.survivors if s["has_encoding"])
    got = get(url, f"/survivors/{sid}", ADMIN_TOKEN, params={"include_encoding": "true"}).json()
    assert len(got["encoding"]) == 128
    np.testing.assert_array_equal(np.asarray(got["encoding"], dtype=np.float32), _stored(data, sid))
    assert get(url, f"/survivors/{sid}", ADMIN_TOKEN).json()["encoding"] is None  # only when asked
    faceless = next(s["id"] for s in data.survivors if not s["has_encoding"])
    got = get(url, f"/survivors/{faceless}", ADMIN_TOKEN, params={"include_encoding": "true"}).json()
    assert got["encoding"] is None and got["has_encoding"] is False


def _yaml(tmp_path, text: str):
    path = tmp_path / "tokens.yaml"
    path.write_text(text)
    return path


def test_from_file_loads_names_roles_and_digests_only(tmp_path):
    token = "s3cret-token-for-team-b"
    cfg = AuthConfig.from_file(_yaml(tmp_path, f"tokens:\n  - {{name: team-b, role: reader, token: {token}}}\n"
                                               f"  - {{name: boss, role: admin, token: {'a' * 40}}}\n"))
    assert [(e.name, e.role) for e in cfg.tokens] == [("team-b", "reader"), ("boss", "admin")]
    assert cfg.authenticate(token) == Principal("team-b", "reader")
    assert token not in repr(cfg) and all(token not in map(str, vars(e).values()) for e in cfg.tokens)


@pytest.mark.parametrize(("text", "reason"), [
    ("tokens:\n  - {name: a, role: chief, token: 0123456789abcdef}\n", "role"),
    ("tokens:\n  - {name: a, role: reader, token: short}\n", "at least 16"),
    ("tokens:\n  - {name: a, role: reader, token: ''}\n", "at least 16"),
    ("tokens:\n  - {name: a, role: reader, token: 0123456789abcdef}\n"
     "  - {name: a, role: admin, token: fedcba9876543210}\n", "duplicate name"),
    ("tokens:\n  - {name: a, role: reader, token: 0123456789abcdef}\n"
     "  - {name: b, role: admin, token: 0123456789abcdef}\n", "duplicate token"),
    ("tokens:\n  - {name: a, role: reader, token: 0123456789abcdef, extra: 1}\n", "unknown key"),
    ("tokens:\n  - {name: 'a b', role: reader, token: 0123456789abcdef}\n", "name"),
    ("tokens: []\n", "no API tokens configured"),
    ("tokens: {a: 1}\n", "expected a mapping"),
    ("[1, 2]\n", "expected a mapping"),
    ("tokens: [\n", "not valid YAML"),
])
def test_bad_token_files_are_config_errors_naming_the_file(tmp_path, text, reason):
    path = _yaml(tmp_path, text)
    with pytest.raises(ConfigError, match=reason) as err:
        AuthConfig.from_file(path)
    assert str(path) in str(err.value) or "no API tokens" in str(err.value)
    assert "\n" not in str(err.value)


def test_unreadable_token_file(tmp_path):
    with pytest.raises(ConfigError, match="cannot read"):
        AuthConfig.from_file(tmp_path / "missing.yaml")


def test_from_env_and_load():
    env = {"DREUS_DB_TOKENS": f"team-a:reader:{READER_TOKEN}, ground:admin:{ADMIN_TOKEN}"}
    cfg = AuthConfig.from_env(environ=env)
    assert cfg.authenticate(ADMIN_TOKEN) == Principal("ground", "admin")
    assert AuthConfig.load(None, environ=env).authenticate(READER_TOKEN) == Principal("team-a", "reader")
    for bad, reason in (("a:reader", "name:role:token"), (f"a:root:{READER_TOKEN}", "role"),
                        (f"a:reader:{READER_TOKEN},", "entry 2"), ("a:reader:tiny", "at least 16")):
        with pytest.raises(ConfigError, match=reason):
            AuthConfig.from_env(environ={"DREUS_DB_TOKENS": bad})
    for empty in ({}, {"DREUS_DB_TOKENS": "  "}):
        with pytest.raises(ConfigError, match="no API tokens configured"):
            AuthConfig.load(None, environ=empty)
    with pytest.raises(ConfigError, match="no API tokens configured"):
        AuthConfig(())


def test_load_prefers_the_file(tmp_path):
    path = _yaml(tmp_path, f"tokens:\n  - {{name: f, role: responder, token: {RESPONDER_TOKEN}}}\n")
    cfg = AuthConfig.load(str(path), environ={"DREUS_DB_TOKENS": f"e:admin:{ADMIN_TOKEN}"})
    assert cfg.authenticate(RESPONDER_TOKEN) == Principal("f", "responder") and cfg.authenticate(ADMIN_TOKEN) is None


def test_authenticate_compares_every_entry_and_only_whole_tokens(monkeypatch):
    calls = []
    real = auth_mod.hmac.compare_digest
    monkeypatch.setattr(auth_mod.hmac, "compare_digest", lambda a, b: calls.append(1) or real(a, b))
    assert AUTH.authenticate(READER_TOKEN) == Principal("team-a", "reader")  # the first entry matches ...
    assert len(calls) == len(AUTH.tokens)  # ... and every other entry is still compared
    for wrong in (READER_TOKEN[:16], READER_TOKEN[:-1], "", READER_TOKEN + " "):
        assert AUTH.authenticate(wrong) is None


def test_roles_are_ordered():
    assert ROLES == ("reader", "responder", "admin")
    assert role_at_least("admin", "reader") and role_at_least("responder", "responder")
    assert not role_at_least("reader", "responder") and not Principal("x", "responder").can("admin")
    with pytest.raises(ValueError):
        require("root")
