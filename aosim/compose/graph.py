"""The service graph: wiring checks, cycles, execution order and output specs.

Lockstep rule: iteration k of a stage runs once every input of iteration k − delay exists.
A cycle whose edges all have delay 0 can never run and is a manifest error.
"""

from __future__ import annotations

from collections.abc import Mapping

from aosim.errors import ManifestError, ParamError
from aosim.stage import PortSpec, RunInfo


def check_graph(manifest, file: str) -> None:
    """Validate wiring and placement, then set the manifest's ``order`` and ``specs``.

    Parameters
    ----------
    manifest : Manifest
        The manifest being built (``load_manifest``); ``order`` (:func:`execution_order`) and
        ``specs`` (:func:`compute_specs`) are set on it.
    file : str
        Manifest file, for errors.

    Raises
    ------
    ManifestError
        Naming the offending key: a process group on two hosts, an input from no service or no
        output, an input from a decimated output, or what :func:`execution_order` and
        :func:`compute_specs` raise.
    """
    by_name = {s.name: s for s in manifest.services}
    hosts_of_process: dict[str, str] = {}
    for s in manifest.services:
        host = hosts_of_process.setdefault(s.process, s.host)
        if host != s.host:
            raise ManifestError(
                file, f"services.{s.name}.host", f"host {host!r}: process group {s.process!r} is already placed there"
            )
        for port, edges in s.inputs.items():
            for j, e in enumerate(edges):
                key = f"services.{s.name}.inputs.{port}"
                if e.source not in by_name:
                    raise ManifestError(file, key, f"a source published by a service; no service {e.source!r}")
                src_cls = by_name[e.source].cls
                out = src_cls.outputs.get(e.port)
                if out is None:
                    raise ManifestError(
                        file,
                        key,
                        f"an output of {e.source} ({src_cls.__name__}): "
                        f"one of {sorted(src_cls.outputs) or 'none'}; nothing publishes {e}",
                    )
                if out.every != 1:
                    raise ManifestError(
                        file,
                        key,
                        f"an output published every iteration; {e} is decimated "
                        f"(every={out.every}) and only for viewers",
                    )
    # the validated graph, set once while the manifest is built (load_manifest): what a run needs
    # beyond it (calibration, channels) is compiled into an immutable plan (aosim.compose.plan)
    manifest.order = execution_order(manifest, file)
    manifest.specs = compute_specs(manifest, file)


def execution_order(manifest, file: str) -> list[str]:
    """Return the topological order of services over delay-0 edges.

    Parameters
    ----------
    manifest : Manifest
        The manifest, its services' inputs parsed.
    file : str
        Manifest file, for errors.

    Returns
    -------
    list of str
        Every service name, each after the sources of its delay-0 inputs (Kahn's algorithm, stable
        in manifest order).

    Raises
    ------
    ManifestError
        If a cycle has no delay, naming the cycle.
    """
    names = [s.name for s in manifest.services]
    deps: dict[str, set[str]] = {n: set() for n in names}
    for s in manifest.services:
        for edges in s.inputs.values():
            for e in edges:
                if e.delay == 0:
                    deps[s.name].add(e.source)
    order: list[str] = []
    remaining = list(names)
    while remaining:
        ready = [n for n in remaining if deps[n] <= set(order)]
        if not ready:
            cycle = _find_cycle({n: deps[n] - set(order) for n in remaining})
            raise ManifestError(
                file,
                f"services.{cycle[0]}.inputs",
                "a delay >= 1 on a feedback edge; cycle without delay: " + " -> ".join(cycle),
            )
        order.append(ready[0])
        remaining.remove(ready[0])
    return order


def _find_cycle(deps: dict[str, set]) -> list[str]:
    start = next(iter(deps))
    path, node = [], start
    while node not in path:
        path.append(node)
        node = sorted(deps[node])[0]
    cycle = path[path.index(node) :] + [node]
    return list(reversed(cycle))


def run_info(manifest, run_id: str | None = None) -> RunInfo:
    """Return the RunInfo stages see before the run is planned.

    That is, in ``output_specs`` and ``calibration_iterations``: no calibration iterations yet. At
    run time stages get ``Plan.run_info``.

    Parameters
    ----------
    manifest : Manifest
        The manifest (its ``run`` settings).
    run_id : str, optional
        The run's id; default the run's name.

    Returns
    -------
    RunInfo
        Name, run id, seed, ``dt_s`` (seconds per iteration) and iteration count of the run.
    """
    r = manifest.run
    return RunInfo(name=r.name, run_id=run_id or r.name, seed=r.seed, dt_s=r.dt_s, iterations=r.iterations)


def input_specs_for(manifest, service, specs: Mapping) -> dict:
    """Return the specs of a service's inputs, from the specs of their sources.

    Parameters
    ----------
    manifest : Manifest
        The manifest.
    service : ServiceSpec
        The service whose inputs are wanted.
    specs : Mapping
        Output specs known so far: service name -> {port: PortSpec}.

    Returns
    -------
    dict
        Input port -> PortSpec (a list of them for ``many`` inputs; None where not yet known).
    """
    out = {}
    for port, edges in service.inputs.items():
        got = [specs.get(e.source, {}).get(e.port) for e in edges]
        out[port] = got if service.cls.inputs[port].many else (got[0] if got else None)
    return out


def compute_specs(manifest, file: str) -> dict[str, dict[str, PortSpec]]:
    """Return the output specs of every service.

    A stage is asked once the specs of every input it needs are known (inputs with
    ``needs_spec=False`` do not count), so loops resolve.

    Parameters
    ----------
    manifest : Manifest
        The manifest, its ``order`` set (:func:`execution_order`).
    file : str
        Manifest file, for errors.

    Returns
    -------
    dict of str to dict of str to PortSpec
        Service name -> output port -> spec (shape, dtype, units, metadata with ``producer``).

    Raises
    ------
    ManifestError
        Naming the service: a ParamError raised by ``output_specs`` (physics errors), specs missing
        an output, or inputs whose specs wait on each other.
    """
    info = run_info(manifest)
    specs: dict[str, dict[str, PortSpec]] = {}
    by_name = {s.name: s for s in manifest.services}
    pending = list(manifest.order)
    relaxed = False  # when stuck, a stage may go ahead without the specs of its delayed inputs
    while pending:
        progressed = False
        for name in list(pending):
            s = by_name[name]
            needed = [
                e.source
                for port, edges in s.inputs.items()
                if s.cls.inputs[port].needs_spec
                for e in edges
                if not (relaxed and e.delay > 0)
            ]
            if any(src not in specs for src in needed):
                continue
            try:
                got = s.cls.output_specs(s.params, info, input_specs_for(manifest, s, specs))
            except ParamError as exc:
                raise ManifestError(file, f"services.{name}.params", str(exc)) from None
            missing = set(s.cls.outputs) - set(got)
            if missing:
                raise ManifestError(
                    file, f"services.{name}.impl", f"an implementation whose output_specs covers {sorted(missing)}"
                )
            for spec in got.values():
                spec.meta.setdefault("producer", name)  # consumers learn which service a spec is from
            specs[name] = got
            pending.remove(name)
            progressed = True
        if progressed:
            relaxed = False
            continue
        if not relaxed:
            relaxed = True
            continue
        if not progressed:
            raise ManifestError(
                file,
                f"services.{pending[0]}.inputs",
                f"inputs whose specs can be resolved; {', '.join(pending)} wait on each other "
                "(mark an input needs_spec=False in the stage)",
            )
    return specs


def consumers(manifest) -> dict[tuple[str, str], list[tuple[str, str, int]]]:
    """Return who consumes each output.

    Parameters
    ----------
    manifest : Manifest
        The manifest.

    Returns
    -------
    dict of tuple of (str, str) to list of tuple of (str, str, int)
        ``(source service, port)`` -> ``[(consumer service, input port, delay in iterations)]``.
    """
    out: dict[tuple[str, str], list] = {}
    for s in manifest.services:
        for port, edges in s.inputs.items():
            for e in edges:
                out.setdefault((e.source, e.port), []).append((s.name, port, e.delay))
    return out


def describe(manifest) -> str:
    """Return the human-readable graph and placement (for `aosim check`).

    Parameters
    ----------
    manifest : Manifest
        The validated manifest.

    Returns
    -------
    str
        Services in execution order with their inputs and outputs (dtype, shape, units, MiB), then
        hosts and process groups.
    """
    lines = [
        f"run {manifest.run.name}: {manifest.run.iterations} iterations of {manifest.run.dt_s * 1e3:g} ms, "
        f"seed {manifest.run.seed}",
        "",
        "services (execution order):",
    ]
    by_name = {s.name: s for s in manifest.services}
    for name in manifest.order:
        s = by_name[name]
        lines.append(f"  {name:<12} {s.impl}")
        for port, edges in s.inputs.items():
            if edges:
                lines.append(f"      in  {port:<10} <- {', '.join(str(e) for e in edges)}")
        for port, spec in manifest.specs[name].items():
            lines.append(
                f"      out {port:<10} {spec.dtype}{list(spec.shape)} [{spec.units}] {spec.nbytes / 2**20:.2f} MiB"
            )
    lines += ["", "placement:"]
    for host in manifest.hosts.values():
        groups = {p: svcs for p, svcs in manifest.processes.items() if manifest.process_host(p) == host.name}
        if not groups:
            continue
        lines.append(f"  host {host.name} ({host.address})")
        for p, svcs in groups.items():
            lines.append(f"    process {p}: {', '.join(svcs)}")
    return "\n".join(lines)
