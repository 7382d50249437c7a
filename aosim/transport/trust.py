"""Who may join a run's bus and what they may put on it: Zenoh's own authentication and access control.

A run has a **credential**: two passwords, one for its participants (the launchers and worker
processes, Zenoh user ``aosim-run``) and one for its clients (``aosim ctl``, ``aosim.connect``,
viewers: Zenoh user ``aosim-client``). Every participant listens with a Zenoh user/password
dictionary holding both, so a peer without one of the two passwords cannot open a session with it
(Zenoh ``transport/auth/usrpwd``, checked when the link is established). Zenoh access control
(``access_control``) then lets no ``aosim-client`` session put, delete, declare a queryable or a
liveliness token, or send a reply, on any key: only participants write the run's data, lane, event,
stop, stamps, progress, status, set-up and hold-state keys; clients query ``ctl/**`` and subscribe.

Zenoh's user/password authentication is one-way: the side that accepts a link learns the other's
user name, the side that opens it does not. That is why access control here denies the client user
(always the opening side: clients never listen) rather than allowing participants by name (a
participant that opened a link could not tell the acceptor's name, and a default-deny policy would
drop everything on that link).

Between hosts, ``[bus] tls = true`` replaces TCP by TLS with certificates checked both ways (Zenoh
``transport/link/tls``, ``enable_mtls``): a host without a certificate signed by the run's CA cannot
open or accept a link, and the traffic is encrypted. User/password authentication applies on top.

See docs/security.md.
"""

from __future__ import annotations

import dataclasses
import json
import os
import secrets
from pathlib import Path

from aosim.errors import AosimError

PARTICIPANT_USER = "aosim-run"
CLIENT_USER = "aosim-client"
# what a client session may never send towards a participant (every key): the run's own keys are
# written by participants only; queries (ctl/**) and subscriptions stay allowed
CLIENT_DENIED = ["put", "delete", "declare_queryable", "liveliness_token", "reply"]


@dataclasses.dataclass(frozen=True)
class Tls:
    """Certificate files of one host (PEM).

    Parameters
    ----------
    ca : str
        The CA certificate that signed every host's certificate.
    certificate : str
        This host's certificate.
    private_key : str
        This host's private key.
    """

    ca: str
    certificate: str
    private_key: str


@dataclasses.dataclass(frozen=True)
class Credential:
    """The passwords of one run (see the module docstring).

    Parameters
    ----------
    participant_password : str
        The password of Zenoh user ``aosim-run`` (launchers and workers); "" in a client's copy.
    client_password : str
        The password of Zenoh user ``aosim-client`` (control clients, viewers).
    """

    participant_password: str
    client_password: str

    @staticmethod
    def new() -> "Credential":
        """Return a credential with two fresh random passwords (192 bits each).

        Returns
        -------
        Credential
            The new credential.
        """
        return Credential(secrets.token_urlsafe(24), secrets.token_urlsafe(24))

    def client_only(self) -> "Credential":
        """Return the same credential without the participant password (what a client needs).

        Returns
        -------
        Credential
            Its ``participant_password`` is "".
        """
        return Credential("", self.client_password)

    def to_json(self) -> dict:
        """Return the credential as a JSON-able dict.

        Returns
        -------
        dict of str to str
            ``{"participant_password": ..., "client_password": ...}``.
        """
        return {"participant_password": self.participant_password, "client_password": self.client_password}


def write_private(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` readable and writable by its owner only (0600), whatever the umask.

    It goes through a temporary file and a rename, so a reader never sees half a file. The folder is
    created if needed.

    Parameters
    ----------
    path : Path
        The file to write.
    text : str
        Its contents.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{secrets.token_hex(4)}")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def save_credential(path: Path, cred: Credential) -> None:
    """Write a credential file (JSON, 0600).

    Parameters
    ----------
    path : Path
        The file to write.
    cred : Credential
        The credential.
    """
    write_private(path, json.dumps(cred.to_json(), indent=2) + "\n")


def load_credential(path: str | Path) -> Credential:
    """Read a credential file.

    Parameters
    ----------
    path : str or Path
        A file written by :func:`save_credential` (mode 0600).

    Returns
    -------
    Credential
        The credential (``participant_password`` "" in a client's file).

    Raises
    ------
    AosimError
        One line naming the file and what is wrong: unreadable, not JSON, a password shorter than 16
        characters or holding ':' or a newline, no client password, or readable by other users.
    """
    path = Path(path)
    try:
        raw = json.loads(path.read_text())
    except PermissionError:
        raise AosimError(
            f"{path}: cannot read the run's credential (permission denied: it belongs to the user who started the run)"
        ) from None
    except FileNotFoundError:
        raise AosimError(f"{path}: no such credential file") from None
    except (OSError, ValueError) as exc:
        raise AosimError(f"{path}: a JSON credential file, got: {exc}") from None
    if not isinstance(raw, dict):
        raise AosimError(f"{path}: a JSON object with client_password (and participant_password)")
    fields = {}
    for key in ("participant_password", "client_password"):
        value = raw.get(key, "")
        if not isinstance(value, str) or (value and len(value) < 16) or ":" in value or "\n" in value:
            raise AosimError(f"{path}: {key}: a string of >= 16 characters without ':' or newlines")
        fields[key] = value
    if not fields["client_password"]:
        raise AosimError(f"{path}: client_password: a string of >= 16 characters")
    if mode_too_open(path):
        raise AosimError(f"{path}: readable by other users (mode {path.stat().st_mode & 0o777:o}); chmod 600 it")
    return Credential(**fields)


def mode_too_open(path: Path) -> bool:
    """Return whether ``path`` is readable, writable or executable by its group or others.

    Parameters
    ----------
    path : Path
        An existing file.

    Returns
    -------
    bool
        True when any of the mode bits 0o077 is set.
    """
    return bool(path.stat().st_mode & 0o077)


def write_dictionary(path: Path, cred: Credential) -> None:
    """Write Zenoh's user/password dictionary of a participant (``user:password`` per line, 0600).

    Parameters
    ----------
    path : Path
        The file to write.
    cred : Credential
        The run's credential (both passwords).
    """
    write_private(path, f"{PARTICIPANT_USER}:{cred.participant_password}\n{CLIENT_USER}:{cred.client_password}\n")


@dataclasses.dataclass(frozen=True)
class Trust:
    """What one Zenoh session presents and checks (see :func:`apply`).

    Parameters
    ----------
    user : str
        The Zenoh user it presents (``aosim-run`` or ``aosim-client``).
    password : str
        Its password.
    dictionary_file : str or None, default None
        Participants: the user/password dictionary of the users they accept.
    access_control : bool, default False
        Participants: deny the client user any write.
    tls : Tls or None, default None
        Certificate files for mutual TLS; None: no TLS.
    acl : dict or None, default None
        ``bus.isolate_participants``: the run's access control (:func:`isolation_acl`), in place of
        ``access_control``'s; None: none of its own.
    """

    user: str
    password: str
    dictionary_file: str | None = None  # participants: the users they accept
    access_control: bool = False  # participants: deny the client user any write
    tls: Tls | None = None
    # bus.isolate_participants: the access control of :func:`isolation_acl` (replaces the one above)
    acl: dict | None = None


def participant_trust(
    cred: Credential, dictionary_file: str | Path, tls: Tls | None = None, acl: dict | None = None
) -> Trust:
    """Return the trust of a participant: user ``aosim-run``, the dictionary, access control on.

    Parameters
    ----------
    cred : Credential
        The run's credential (with its participant password).
    dictionary_file : str or Path
        The user/password dictionary (:func:`write_dictionary`).
    tls : Tls or None, optional
        This host's certificate files; None (default): no TLS.
    acl : dict or None, optional
        ``bus.isolate_participants``: the run's access control (:func:`isolation_acl`), in place
        of the one that only denies clients' writes; None (default): that one.

    Returns
    -------
    Trust
        What the participant's session presents and checks.

    Raises
    ------
    AosimError
        If the credential has no participant password (a client's copy).
    """
    if not cred.participant_password:
        raise AosimError("this credential has no participant_password: only clients can use it")
    return Trust(PARTICIPANT_USER, cred.participant_password, str(dictionary_file), True, tls, acl)


def client_trust(cred: Credential, tls: Tls | None = None, acl: dict | None = None) -> Trust:
    """Return the trust of a client: user ``aosim-client`` and its password.

    Parameters
    ----------
    cred : Credential
        The run's credential (its client password).
    tls : Tls or None, optional
        The client's certificate files; None (default): no TLS.
    acl : dict or None, optional
        ``bus.isolate_participants``: the run's access control (:func:`isolation_acl`), so that the
        client too takes each key only from its owner; None (default): none.

    Returns
    -------
    Trust
        What the client's session presents.
    """
    return Trust(CLIENT_USER, cred.client_password, None, False, tls, acl)


def access_control_config() -> dict:
    """Return Zenoh's ``access_control``: default allow, and deny every write of the client user.

    Returns
    -------
    dict
        The ``access_control`` section: the client user's put, delete, queryable, liveliness token
        and reply denied on every key (ingress).
    """
    return {
        "enabled": True,
        "default_permission": "allow",
        "rules": [
            {
                "id": "clients-never-write",
                "permission": "deny",
                "flows": ["ingress"],
                "messages": CLIENT_DENIED,
                "key_exprs": ["**"],
            }
        ],
        "subjects": [{"id": "clients", "usernames": [CLIENT_USER]}],
        "policies": [{"rules": ["clients-never-write"], "subjects": ["clients"]}],
    }


# bus.isolate_participants: what any certificate of the run (participants and clients) may send to a
# participant on any key: reads (subscriptions, queries); the writes are granted per owner below
READ_MESSAGES = ["declare_subscriber", "query", "declare_liveliness_subscriber", "liveliness_query"]
ALL_MESSAGES = READ_MESSAGES + ["put", "delete", "declare_queryable", "reply", "liveliness_token"]


@dataclasses.dataclass(frozen=True)
class Owned:
    """The keys one participant alone writes, relative to the run (:mod:`aosim.transport.keys`).

    Parameters
    ----------
    puts : list of str
        Keys of its puts (frames, lane descriptors, progress, views, stamps, events, ...).
    tokens : list of str
        Keys of its liveliness tokens (``alive/<p>``, ``ready/<p>/*``).
    queryables : list of str
        Keys of its control queryables (``ctl/...``), and of their replies.
    """

    puts: list[str]
    tokens: list[str]
    queryables: list[str]


def isolation_acl(run_id: str, owners: dict[str, Owned], client_cn: str = CLIENT_USER) -> dict:
    """Build the Zenoh ``access_control`` of every participant with ``bus.isolate_participants``.

    Every link is mutual TLS and a certificate's common name (CN) is its participant's name
    (pki.py), which Zenoh matches on the links a peer opened and on those it accepted alike
    (measured: bench/participant_isolation_probe.py). Default deny; every certificate of the run may
    subscribe and query; each participant may put, declare tokens and queryables, and reply, only on
    the keys it owns. The client's CN gets the reads only. A message that no rule allows is dropped
    by Zenoh at the receiving participant.

    Parameters
    ----------
    run_id : str
        The run whose keys (``aosim/<run_id>/...``) the rules name.
    owners : dict of str to Owned
        Participant name (its certificate's CN) -> the keys it owns.
    client_cn : str
        The CN of the clients' certificate.

    Returns
    -------
    dict
        The ``access_control`` section of a Zenoh configuration.
    """
    from aosim.transport import keys

    everyone = [*owners, client_cn]
    subjects = [{"id": f"cn:{n}", "cert_common_names": [n]} for n in everyone]
    rules = [
        {
            "id": "read",
            "permission": "allow",
            "flows": ["ingress"],
            "messages": READ_MESSAGES,
            "key_exprs": ["**"],
        },
        # what this participant sends out is checked where it arrives
        {"id": "send", "permission": "allow", "flows": ["egress"], "messages": ALL_MESSAGES, "key_exprs": ["**"]},
    ]
    policies = [{"rules": ["read", "send"], "subjects": [s["id"] for s in subjects]}]
    for name, own in owners.items():
        mine = []
        for messages, rel in (
            (["put", "delete"], own.puts),
            (["liveliness_token"], own.tokens),
            (["declare_queryable", "reply"], own.queryables),
        ):
            if rel:
                rid = f"{name}:{messages[0]}"
                rules.append(
                    {
                        "id": rid,
                        "permission": "allow",
                        "flows": ["ingress"],
                        "messages": messages,
                        "key_exprs": [keys.under(run_id, k) for k in rel],
                    }
                )
                mine.append(rid)
        policies.append({"rules": mine, "subjects": [f"cn:{name}"]})
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }


def apply(config, trust: Trust | None) -> None:
    """Insert ``trust`` into a ``zenoh.Config`` (nothing when None: an open bus).

    Parameters
    ----------
    config : zenoh.Config
        The config, changed in place.
    trust : Trust or None
        User/password (and dictionary), access control and TLS to insert.
    """
    if trust is None:
        return
    usrpwd = {"user": trust.user, "password": trust.password}
    if trust.dictionary_file:
        usrpwd["dictionary_file"] = trust.dictionary_file
    config.insert_json5("transport/auth/usrpwd", json.dumps(usrpwd))
    if trust.acl is not None:
        config.insert_json5("access_control", json.dumps(trust.acl))
    elif trust.access_control:
        config.insert_json5("access_control", json.dumps(access_control_config()))
    if trust.tls is not None:
        t = trust.tls
        config.insert_json5(
            "transport/link/tls",
            json.dumps(
                {
                    "root_ca_certificate": t.ca,
                    "listen_private_key": t.private_key,
                    "listen_certificate": t.certificate,
                    "enable_mtls": True,
                    "connect_private_key": t.private_key,
                    "connect_certificate": t.certificate,
                    "verify_name_on_connect": True,
                }
            ),
        )


def tls_from_env() -> Tls | None:
    """Return a client's TLS files from ``AOSIM_TLS_CA``, ``AOSIM_TLS_CERT``, ``AOSIM_TLS_KEY``.

    Returns
    -------
    Tls or None
        The files; None when none of the three is set.

    Raises
    ------
    AosimError
        If some but not all of the three are set.
    """
    names = ("AOSIM_TLS_CA", "AOSIM_TLS_CERT", "AOSIM_TLS_KEY")
    ca, cert, key = (os.environ.get(n) for n in names)
    if not (ca or cert or key):
        return None
    if not (ca and cert and key):
        raise AosimError(f"TLS for a client needs all of {', '.join(names)}")
    return Tls(ca, cert, key)
