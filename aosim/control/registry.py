"""Where running simulations can be found: one small JSON file per run on this host.

``$AOSIM_RUNTIME_DIR`` (default ``~/.cache/aosim/runs``)/<run_id>.json holds the run name, its bus
endpoints (every participant listens on one), the launcher's pid and the start time. `aosim ps`,
`aosim view` and `aosim.connect` read it; a client on another host passes the endpoints itself.

Beside it, owner-only (0600) and per host: ``<run_id>.<host>.participant.json`` (the run's credential: both passwords),
``<run_id>.<host>.client.json`` (the client password only: what ``aosim ctl``, ``aosim.connect`` and viewers
read) and ``<run_id>.<host>.users`` (the Zenoh user/password dictionary every participant checks links
against); see aosim/transport/trust.py and docs/security.md. They go when the run unregisters.
"""

from __future__ import annotations

import json
import os
import shutil
import time
from pathlib import Path

from aosim.atomic_files import write_json_atomic
from aosim.errors import AosimError
from aosim.transport.trust import (
    Credential,
    Tls,
    Trust,
    client_trust,
    load_credential,
    participant_trust,
    save_credential,
    tls_from_env,
    write_dictionary,
)


def runtime_dir() -> Path:
    """Return the folder of the run registrations on this host.

    Returns
    -------
    pathlib.Path
        ``$AOSIM_RUNTIME_DIR``, default ``~/.cache/aosim/runs``.
    """
    return Path(os.environ.get("AOSIM_RUNTIME_DIR") or Path.home() / ".cache" / "aosim" / "runs")


def register(run_id: str, name: str, endpoints: list[str], out_dir, extra: dict | None = None) -> Path:
    """Register a run on this host: ``<run_id>.json`` in :func:`runtime_dir`.

    Parameters
    ----------
    run_id : str
        The run's bus id.
    name : str
        The run's name (``run.name``).
    endpoints : list of str
        The run's bus endpoints (every participant listens on one).
    out_dir : str or pathlib.Path
        The run's output folder.
    extra : dict, optional
        More entries (placement, ``auth``, ``client_credential``).

    Returns
    -------
    pathlib.Path
        The registration file (it also records this process's pid and the start time).
    """
    path = runtime_dir() / f"{run_id}.json"
    write_json_atomic(
        path,
        {
            "run_id": run_id,
            "name": name,
            "endpoints": endpoints,
            "pid": os.getpid(),
            "started": time.time(),
            "out_dir": str(out_dir),
            **(extra or {}),
        },
    )
    return path


def unregister(run_id: str) -> None:
    """Remove a run's registration and every host's credential files of it here.

    Parameters
    ----------
    run_id : str
        The run's bus id.
    """
    (runtime_dir() / f"{run_id}.json").unlink(missing_ok=True)
    for suffix in TRUST_FILES:
        for f in runtime_dir().glob(f"{run_id}.*{suffix}"):
            f.unlink(missing_ok=True)
    for d in runtime_dir().glob(f"{run_id}.*{PKI_SUFFIX}"):
        shutil.rmtree(d, ignore_errors=True)


def remove_trust(run_id: str, host: str) -> None:
    """Remove one host's credential files of a run (a launcher that does not register the run).

    Parameters
    ----------
    run_id : str
        The run's bus id.
    host : str
        The host's name in the manifest.
    """
    for suffix in TRUST_FILES:
        (runtime_dir() / f"{run_id}.{host}{suffix}").unlink(missing_ok=True)
    shutil.rmtree(runtime_dir() / f"{run_id}.{host}{PKI_SUFFIX}", ignore_errors=True)


TRUST_FILES = (".participant.json", ".client.json", ".users")
PKI_SUFFIX = ".pki"  # bus.isolate_participants: a folder (0700) of the run's certificates


def create_isolation(run_id: str, host: str, owners: dict, local: dict[str, str], given: Path | None = None) -> dict:
    """Make (or take) the certificates and the access control of ``bus.isolate_participants`` on this host.

    Parameters
    ----------
    run_id, host : str
        The run and this host: the files go to ``<registry>/<run_id>.<host>.pki/`` (mode 0700).
    owners : dict of str to aosim.transport.trust.Owned
        Every participant's name (on every host) -> the keys it owns (``session_plan.ownership``).
    local : dict of str to str
        This host's participants -> the address each listens on (named in its certificate).
    given : pathlib.Path or None, optional
        Certificates made ahead of the run (:func:`given_certificates`): checked, and this host's
        copied in. None: a new CA and certificates, made here (a run on one host).

    Returns
    -------
    dict
        ``{"dir": folder, "acl": acl.json}``: what a participant needs to find its own files
        (:func:`participant_session_trust`); the files themselves are 0600. A client's
        certificate is ``aosim.client.pem``/``.key`` there (:func:`client_tls`).

    Raises
    ------
    AosimError
        When a given certificate this host needs is missing or wrong (pki.check_certificates).
    """
    from aosim.transport.pki import check_certificates
    from aosim.transport.trust import isolation_acl, write_private

    folder = runtime_dir() / f"{run_id}.{host}{PKI_SUFFIX}"
    if given is None:
        make_certificates(folder, local)
    else:
        check_certificates(given, {**local, CLIENT_CN: ""})
        folder.mkdir(mode=0o700, parents=True, exist_ok=True)
        os.chmod(folder, 0o700)
        names = ["ca.pem"] + [f"{n}.{ext}" for n in [*local, CLIENT_CN] for ext in ("pem", "key")]
        for name in names:
            write_private(folder / name, (given / name).read_text())
    acl = isolation_acl(run_id, owners, CLIENT_CN)
    write_private(folder / "acl.json", json.dumps(acl, indent=1) + "\n")
    return {"dir": str(folder), "acl": str(folder / "acl.json")}


def make_certificates(folder: Path, addresses: dict[str, str]) -> None:
    """Make a run's CA, a certificate per participant and the client's in ``folder`` (pki.make_run_pki).

    Parameters
    ----------
    folder : pathlib.Path
        Created with mode 0700.
    addresses : dict of str to str
        Participant name -> the address it listens on (its certificate names it); the client's
        certificate names the first.
    """
    from aosim.transport.pki import make_run_pki

    make_run_pki(folder, [*addresses, CLIENT_CN], {**addresses, CLIENT_CN: next(iter(addresses.values()))})


def given_certificates(credential: str | Path | None) -> Path | None:
    """Return the folder of certificates made beside a credential file, if there is one.

    Parameters
    ----------
    credential : str or pathlib.Path or None
        A credential file (``aosim up --credential``).

    Returns
    -------
    pathlib.Path or None
        ``<credential without its suffix>.pki`` (``aosim credential FILE --isolation MANIFEST``
        makes it) when that folder exists; None otherwise.
    """
    if not credential:
        return None
    folder = certificates_beside(credential)
    return folder if folder.is_dir() else None


def certificates_beside(credential: str | Path) -> Path:
    """Return where ``aosim credential FILE --isolation`` puts the run's certificates.

    Parameters
    ----------
    credential : str or pathlib.Path
        The credential file.

    Returns
    -------
    pathlib.Path
        ``FILE`` without its suffix, + ``.pki`` (``cred.json`` -> ``cred.pki``), beside it.
    """
    path = Path(credential)
    return path.with_name(path.stem + PKI_SUFFIX)


# the common name of a run's client certificate (bus.isolate_participants): no participant can have
# it (launchers are "launcher-<host>", process names have letters, digits, '-', '_' and at most
# ".<digits>" parts: compose/manifest.py _MEMBER_RE, shards.py _PROCESS_RE)
CLIENT_CN = "aosim.client"


def client_tls(isolation: dict | None) -> Tls | None:
    """Return a client's TLS files of a run with ``bus.isolate_participants``.

    Parameters
    ----------
    isolation : dict or None
        The registry entry's ``isolation`` (:func:`create_isolation`'s return value).

    Returns
    -------
    aosim.transport.trust.Tls or None
        The run's CA and the client certificate and key; None for a run without isolation.
    """
    if not isolation:
        return None
    return certificate_tls(Path(isolation["dir"]), CLIENT_CN)


def certificate_tls(folder: Path, name: str) -> Tls:
    """Return the TLS files of ``name`` in a folder of the run's certificates (pki.make_run_pki).

    Parameters
    ----------
    folder : pathlib.Path
        The folder: ``ca.pem``, ``<name>.pem``, ``<name>.key``.
    name : str
        A participant's name or :data:`CLIENT_CN`.

    Returns
    -------
    aosim.transport.trust.Tls
        The run's CA, ``name``'s certificate and its private key (paths).
    """
    return Tls(str(folder / "ca.pem"), str(folder / f"{name}.pem"), str(folder / f"{name}.key"))


def create_trust(run_id: str, host: str, given: str | Path | None = None) -> dict[str, str]:
    """Write the run's credential files on this host (module doc).

    Parameters
    ----------
    run_id : str
        The run's bus id.
    host : str
        This host's name in the manifest.
    given : str or pathlib.Path, optional
        A credential file the user made (e.g. with ``aosim credential``, needed when a run spans
        hosts); default a new credential.

    Returns
    -------
    dict of str to str
        ``{"participant": path, "client": path, "users": path}``.
    """
    cred = load_credential(given) if given else Credential.new()
    d = runtime_dir()
    paths = {k: str(d / f"{run_id}.{host}{s}") for k, s in zip(("participant", "client", "users"), TRUST_FILES)}
    save_credential(Path(paths["participant"]), cred)
    save_credential(Path(paths["client"]), cred.client_only())
    write_dictionary(Path(paths["users"]), cred)
    return paths


def participant_session_trust(
    files: dict | None, tls=None, isolation: dict | None = None, me: str = ""
) -> Trust | None:
    """Return a participant's Trust from the files of :func:`create_trust`.

    Parameters
    ----------
    files : dict or None
        What :func:`create_trust` returned; None (or empty) for an unauthenticated bus.
    tls : aosim.transport.trust.Tls, optional
        The host's TLS files (``session_plan.host_tls``), None without TLS.
    isolation : dict or None, optional
        ``bus.isolate_participants``: what :func:`create_isolation` returned; the participant's
        own certificate there replaces ``tls`` and the run's access control applies.
    me : str, optional
        This participant's name (its certificate's file name), with ``isolation``.

    Returns
    -------
    aosim.transport.trust.Trust or None
        None for an unauthenticated bus.
    """
    if not files:
        return None
    acl = None
    if isolation:  # bus.isolate_participants: this participant's own certificate, and the run's rules
        tls = certificate_tls(Path(isolation["dir"]), me)
        acl = _isolation_acl(isolation)
    return participant_trust(load_credential(files["participant"]), files["users"], tls, acl)


def _isolation_acl(isolation: dict) -> dict:
    try:
        return json.loads(Path(isolation["acl"]).read_text())
    except (OSError, ValueError) as exc:
        raise AosimError(f"{isolation['acl']}: the run's access control: {exc}") from None


def client_session_trust(run: str, info: dict | None = None, credential: str | Path | None = None) -> Trust | None:
    """Return a client's Trust.

    TLS files for the client come from the run's registration on this host (``bus.isolate_participants``),
    else from the certificates made beside the credential file (``aosim credential FILE --isolation``:
    its client certificate, checked), else from ``$AOSIM_TLS_CA``, ``$AOSIM_TLS_CERT``, ``$AOSIM_TLS_KEY``.

    Parameters
    ----------
    run : str
        The run's id or name (in the error message).
    info : dict, optional
        The run's registration (:func:`find`), if it runs on this host.
    credential : str or pathlib.Path, optional
        A credential file; it comes first, then the credential of the registered run ``info``,
        then ``$AOSIM_CREDENTIAL``.

    Returns
    -------
    aosim.transport.trust.Trust or None
        None if there is no credential (the run's bus is then expected to be open).

    Raises
    ------
    AosimError
        When the registered run authenticates but registered no credential.
    """
    path = credential
    if not path and info is not None:
        if not info.get("auth"):
            return None  # bus.auth = false, or a run from before authenticated buses
        path = info.get("client_credential")
        if not path:
            raise AosimError(f"run {run!r} registered no credential: it cannot be reached here")
    path = path or os.environ.get("AOSIM_CREDENTIAL")
    if not path:
        return None
    isolation = info.get("isolation") if info is not None else None
    if isolation:  # the run's client certificate, and its rules: a client too believes only each key's owner
        return client_trust(load_credential(path), client_tls(isolation), _isolation_acl(isolation))
    beside = given_certificates(path)
    if beside is None:
        return client_trust(load_credential(path), tls_from_env())
    # certificates made with the credential (aosim credential --isolation): its client certificate,
    # checked as a launcher checks its participants'; the run's access control needs the run's plan,
    # which a client elsewhere does not have (docs/security.md)
    from aosim.transport.pki import check_certificates

    check_certificates(beside, {CLIENT_CN: ""})
    return client_trust(load_credential(path), certificate_tls(beside, CLIENT_CN))


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
        return True
    except ProcessLookupError:
        return False
    except PermissionError:
        return True


def runs() -> list[dict]:
    """Return the registered runs whose launcher is still alive (stale entries are removed).

    Returns
    -------
    list of dict
        Their registrations (:func:`register`), by file name.
    """
    out: list[dict] = []
    d = runtime_dir()
    if not d.exists():
        return out
    for f in sorted(d.glob("*.json")):
        if f.name.endswith(TRUST_FILES):
            continue
        try:
            info = json.loads(f.read_text())
        except (OSError, ValueError):
            continue
        if not _alive(int(info.get("pid", -1))):
            unregister(f.name.removesuffix(".json"))
            continue
        out.append(info)
    return out


def find(run: str) -> dict:
    """Return the registration of the run whose id is ``run``, or of the only live run named ``run``.

    Parameters
    ----------
    run : str
        A run id or name.

    Returns
    -------
    dict
        The run's registration (:func:`register`).

    Raises
    ------
    AosimError
        When several live runs have that name (listing their ids: a control verb must not pick
        one silently), or none matches.
    """
    live = runs()
    for info in live:
        if info["run_id"] == run:
            return info
    named = sorted([i for i in live if i["name"] == run], key=lambda i: i["started"])
    if len(named) == 1:
        return named[0]
    if named:
        raise AosimError(
            f"run name {run!r} is ambiguous: {len(named)} runs of that name are running "
            f"({', '.join(i['run_id'] for i in named)}); give one of these run ids"
        )
    raise AosimError(
        f"no running simulation {run!r} on this host (running: "
        f"{', '.join(i['run_id'] for i in live) or 'none'}); pass endpoints to connect elsewhere"
    )
