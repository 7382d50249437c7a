"""A run's own certificates: a fresh CA and one certificate per participant.

With ``[bus] isolate_participants`` every link of the run is mutual TLS and each participant presents
a certificate whose common name (CN) is its participant name, so that Zenoh access control can tell
participants apart on every link (trust.py, docs/security.md). On one host they are made at launch;
for a run across hosts ahead of it, beside the run's credential (``aosim credential FILE --isolation
MANIFEST``), and every host's launcher checks the ones it needs (:func:`check_certificates`). The CA
exists only while this module signs: its private key is never written anywhere, so no certificate
can be added to a run once they are made. Made with the ``cryptography`` package (EC P-256, SHA-256).
"""

from __future__ import annotations

import datetime
import ipaddress
import os
from pathlib import Path

from aosim.errors import AosimError
from aosim.transport.trust import mode_too_open, write_private

VALID_DAYS = 365  # a run may last long; the CA's key is gone after launch, so this bounds nothing else


def _key_pem(key) -> str:
    from cryptography.hazmat.primitives import serialization

    return key.private_bytes(
        serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()
    ).decode()


def make_run_pki(folder: Path, names: list[str], address: str | dict[str, str]) -> dict[str, tuple[str, str]]:
    """Make a CA and one certificate per name in ``folder``.

    Parameters
    ----------
    folder : pathlib.Path
        Created with mode 0700 if missing; gets ``ca.pem`` and, per name, ``<name>.pem`` (certificate)
        and ``<name>.key`` (private key, mode 0600).
    names : list of str
        Common names of the certificates (participant names, and the client's).
    address : str or dict of str to str
        The IP address (or host name) every participant listens on, or one per name (participants
        on several hosts): each certificate names it (subjectAltName), since Zenoh checks the name of
        the peer it connects to.

    Returns
    -------
    dict of str to (str, str)
        ``{name: (certificate path, private key path)}``, and ``"ca": (ca.pem, "")``.
    """
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    folder = Path(folder)
    folder.mkdir(mode=0o700, parents=True, exist_ok=True)
    os.chmod(folder, 0o700)
    now = datetime.datetime.now(datetime.timezone.utc)
    start, end = now - datetime.timedelta(minutes=10), now + datetime.timedelta(days=VALID_DAYS)
    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca_name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "aosim run CA")])
    ca = (
        x509.CertificateBuilder()
        .subject_name(ca_name)
        .issuer_name(ca_name)
        .public_key(ca_key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(start)
        .not_valid_after(end)
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(
            x509.KeyUsage(
                digital_signature=False,
                content_commitment=False,
                key_encipherment=False,
                data_encipherment=False,
                key_agreement=False,
                key_cert_sign=True,
                crl_sign=True,
                encipher_only=False,
                decipher_only=False,
            ),
            critical=True,
        )
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(ca_key.public_key()), critical=False)
        .sign(ca_key, hashes.SHA256())
    )
    write_private(folder / "ca.pem", ca.public_bytes(serialization.Encoding.PEM).decode())
    out = {"ca": (str(folder / "ca.pem"), "")}
    for name in names:
        at = address if isinstance(address, str) else address[name]
        try:
            named: x509.GeneralName = x509.IPAddress(ipaddress.ip_address(at))
        except ValueError:  # a host name rather than an address
            named = x509.DNSName(at)
        san = x509.SubjectAlternativeName([named] + ([x509.DNSName("localhost")] if at != "localhost" else []))
        key = ec.generate_private_key(ec.SECP256R1())
        cert = (
            x509.CertificateBuilder()
            .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name)]))
            .issuer_name(ca_name)
            .public_key(key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(start)
            .not_valid_after(end)
            .add_extension(san, critical=False)
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(
                x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]),
                critical=False,
            )
            .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()), critical=False)
            .sign(ca_key, hashes.SHA256())
        )
        write_private(folder / f"{name}.key", _key_pem(key))
        write_private(folder / f"{name}.pem", cert.public_bytes(serialization.Encoding.PEM).decode())
        out[name] = (str(folder / f"{name}.pem"), str(folder / f"{name}.key"))
    return out


def check_certificates(folder: Path, wanted: dict[str, str]) -> None:
    """Check that ``folder`` holds a certificate of its ``ca.pem`` for each wanted name and address.

    Parameters
    ----------
    folder : pathlib.Path
        Certificates made by :func:`make_run_pki` (and copied to this host).
    wanted : dict of str to str
        Common name -> the address its certificate must name (subjectAltName); ``""``: any.

    Raises
    ------
    AosimError
        Naming the first file that is missing, unreadable, a private key readable by other users or
        not the certificate's, a certificate not signed by ``ca.pem``, out of its validity dates, of
        another common name or not naming its address.
    """
    from cryptography import x509
    from cryptography.exceptions import InvalidSignature
    from cryptography.hazmat.primitives import serialization

    folder = Path(folder)

    def read(path: Path) -> bytes:
        try:
            return path.read_bytes()
        except OSError as exc:
            raise AosimError(f"{path}: {exc.strerror or exc}: {HOW_TO_MAKE}") from None

    try:
        ca = x509.load_pem_x509_certificate(read(folder / "ca.pem"))
    except ValueError:
        raise AosimError(f"{folder / 'ca.pem'}: not a PEM certificate: {HOW_TO_MAKE}") from None
    now = datetime.datetime.now(datetime.timezone.utc)
    for name, at in wanted.items():
        path, key_path = folder / f"{name}.pem", folder / f"{name}.key"
        key_pem = read(key_path)
        if mode_too_open(key_path):  # as a credential file: another user could take this participant's place
            mode = key_path.stat().st_mode & 0o777
            raise AosimError(f"{key_path}: readable by other users (mode {mode:o}); chmod 600 it")
        pem = read(path)
        try:
            cert = x509.load_pem_x509_certificate(pem)
            cert.verify_directly_issued_by(ca)
        except (ValueError, TypeError, InvalidSignature) as exc:
            why = "not signed by the CA in ca.pem" if isinstance(exc, InvalidSignature) else str(exc)
            raise AosimError(f"{path}: {why}: {HOW_TO_MAKE}") from None
        try:
            key = serialization.load_pem_private_key(key_pem, password=None)
        except (ValueError, TypeError) as exc:
            raise AosimError(f"{key_path}: not an unencrypted PEM private key ({exc}): {HOW_TO_MAKE}") from None
        if key.public_key() != cert.public_key():
            raise AosimError(f"{key_path}: not the private key of {path.name}: {HOW_TO_MAKE}")
        if not cert.not_valid_before_utc <= now <= cert.not_valid_after_utc:
            raise AosimError(
                f"{path}: valid from {cert.not_valid_before_utc:%Y-%m-%d %H:%M} to "
                f"{cert.not_valid_after_utc:%Y-%m-%d %H:%M} UTC, not now: {HOW_TO_MAKE}"
            )
        cn = [a.value for a in cert.subject.get_attributes_for_oid(x509.oid.NameOID.COMMON_NAME)]
        if cn != [name]:
            raise AosimError(f"{path}: a certificate for {name!r}, got one for {cn}: {HOW_TO_MAKE}")
        if at and not _names_address(cert, at):
            raise AosimError(
                f"{path}: a certificate naming {at} (where {name} listens), got one naming "
                f"{_named(cert)}: {HOW_TO_MAKE}"
            )


def _named(cert) -> list:
    """Return the IP addresses and DNS names in a certificate's subjectAltName ([] without one)."""
    from cryptography import x509

    try:
        san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    except (x509.ExtensionNotFound, ValueError):
        return []
    return [*san.get_values_for_type(x509.IPAddress), *san.get_values_for_type(x509.DNSName)]


def _names_address(cert, address: str) -> bool:
    """Return whether ``cert`` names ``address`` (an IP address compared as an address: ::1 is 0:0:0:0:0:0:0:1)."""
    try:
        wanted: object = ipaddress.ip_address(address)
    except ValueError:
        wanted = address
    return wanted in _named(cert)


# what every refusal of check_certificates ends with
HOW_TO_MAKE = (
    "make the run's certificates with `aosim credential FILE --isolation MANIFEST` (the same --set as the "
    "run) and copy FILE and its .pki folder to every host"
)
