"""``shieldkit verify`` of a local-view shield: the compositional check from the command line,
its certificate of scope "any K on this map", and the re-check of one (the command layer above
``verify.compositional`` and ``verify.certificate``, which it joins)."""

from __future__ import annotations

from typing import Any

from shieldkit.errors import ShieldkitError
from shieldkit.fileio import check_outputs
from shieldkit.local_shield import LocalShield
from shieldkit.verify.compositional import (
    DEFAULT_TRIPLES_PER_CHUNK,
    compositional_lines,
    layout_for,
    recorded_layout,
    verify_compositional,
)
from shieldkit.verify.fleet_audit import AUDIT_FLAGS

_EXHAUSTIVE_ONLY = (
    ("episodes", None, "--episodes"),
    ("policy", None, "--policy"),
    ("work_dir", None, "--work-dir"),
    ("all_violations", None, "--all-violations"),
)


def run_local_verify(args: Any, shield: LocalShield) -> int:
    """``shieldkit verify LOCAL_SHIELD [--layout L]``: the compositional check, its summary,
    ``--json``, and a certificate of scope "any K on this map" when (1') and (2') hold."""
    from shieldkit.verify import certificate as cert_mod

    method = getattr(args, "method", None)
    if method not in (None, "compositional"):
        raise ShieldkitError(
            f"--method {method} checks every state of K agents: give --agents K with it (a "
            "local-view shield is checked for every K with --method compositional)"
        )
    for name, default, flag in _EXHAUSTIVE_ONLY:
        if getattr(args, name, default) not in (default, False):
            raise ShieldkitError(f"{flag} is not an option of the compositional check")
    backend = getattr(args, "backend", None) or "local"
    address = getattr(args, "address", None)
    chunk_size = getattr(args, "chunk_size", None)
    if any(getattr(args, f, None) is not None for f in AUDIT_FLAGS):
        for flag, value in (
            ("--backend ray", backend != "local"),
            ("--address", address),
            ("--chunk-size", chunk_size),
        ):
            if value:
                raise ShieldkitError(f"{flag} is not an option of the liveness audit")
        return run_fleet_audit(args, shield)
    if backend not in ("local", "ray"):
        raise ShieldkitError(f"unknown backend {backend!r}: use local or ray")
    if address and backend != "ray":
        raise ShieldkitError("--address is for --backend ray")
    if chunk_size is not None and chunk_size <= 0:
        raise ShieldkitError(f"--chunk-size must be a positive number of triples, got {chunk_size}")
    check_outputs(
        outputs=[
            ("--json", getattr(args, "json", None)),
            ("--report", getattr(args, "report", None)),
            ("--certificate-out", getattr(args, "certificate_out", None)),
        ],
        inputs=[("the input shield", args.path)],
    )
    layout = layout_for(shield, getattr(args, "layout", None))
    limit = getattr(args, "max_violations", 1000)
    runner = None
    if backend == "ray":
        from shieldkit.verify.distributed import check_reachable, compositional_ray_runner

        if address:
            check_reachable(address)
        runner = compositional_ray_runner(address)
    result = verify_compositional(
        shield,
        layout,
        max_listed=limit,
        chunk_size=DEFAULT_TRIPLES_PER_CHUNK if chunk_size is None else chunk_size,
        runner=runner,
        backend=backend,
    )
    print("\n".join(compositional_lines(result)))
    json_path = getattr(args, "json", None)
    if json_path:
        result.write_json(json_path)
    report_dir = getattr(args, "report", None)
    if report_dir:
        from shieldkit.verify.report import write_compositional_report

        print(f"report      {write_compositional_report(result, report_dir)}")
    if result.certified:
        target = getattr(args, "certificate_out", None) or cert_mod.default_certificate_path(
            args.path
        )
        written = cert_mod.write_certificate(
            cert_mod.build_certificate(result, shield, args.path), target
        )
        print(f"certificate {written}")
    return 0 if result.holds else 1


def run_fleet_audit(args: Any, shield: LocalShield) -> int:
    """``shieldkit verify LOCAL --audit-agents K [--audit-episodes N] [--audit-steps T]``:
    the statistical liveness audit on the fleet env of ``--layout`` (``verify.fleet_audit``);
    exit 1 when it finds a deadlock or an unsafe step, else 0 (a sample, not a proof)."""
    from shieldkit.envs.maps import GridMap
    from shieldkit.verify.fleet_audit import MAX_LISTED, audit_fleet, audit_lines

    agents = getattr(args, "audit_agents", None)
    if agents is None:
        raise ShieldkitError("--audit-episodes and --audit-steps need --audit-agents K")
    for flag, value in (
        ("--agents", getattr(args, "agents", None)),
        ("--certificate-out", getattr(args, "certificate_out", None)),
    ):
        if value is not None:
            raise ShieldkitError(
                f"{flag} is not an option of the liveness audit (a sample writes no certificate "
                "and checks its own K)"
            )
    layout = layout_for(shield, getattr(args, "layout", None))
    episodes = getattr(args, "audit_episodes", None)
    steps = getattr(args, "audit_steps", None)
    try:
        audit = audit_fleet(
            shield,
            GridMap(layout.name, layout.walls),
            int(agents),
            100 if episodes is None else int(episodes),
            500 if steps is None else int(steps),
            seed=int(getattr(args, "seed", 0) or 0),
            max_listed=min(MAX_LISTED, max(0, int(getattr(args, "max_violations", 0) or 0))),
        )
    except ValueError as exc:
        raise ShieldkitError(str(exc)) from None
    print("\n".join(audit_lines(audit)))
    json_path = getattr(args, "json", None)
    if json_path:
        audit.write_json(json_path)
    return 0 if audit.holds else 1


def recheck_local_certificate(args: Any, cert: dict[str, Any], shield: Any) -> int:
    """``verify LOCAL --certificate CERT`` of an "any K on this map" certificate whose hash
    ``verify.command`` has compared: the compositional check again on the map and under the
    goal rule the certificate states, re-derived into a certificate
    (``certificate.local_certificate``) and compared field by field, as an exhaustive
    certificate is."""
    import sys

    from shieldkit.verify import certificate as cert_mod

    source = str(args.certificate)
    if not isinstance(shield, LocalShield):
        raise ShieldkitError("an 'any K on this map' certificate is for a local-view shield")
    layout = recorded_layout(cert)
    freeze = cert.get("env_config", {}).get("freeze_on_goal")
    if not isinstance(freeze, bool):
        raise ShieldkitError(
            f"{source}: certificate field env_config.freeze_on_goal must be true or false"
        )
    result = verify_compositional(shield, layout, freeze_on_goal=freeze, max_listed=10)
    print("\n".join(compositional_lines(result)))
    found, versions = cert_mod.compare_certificate(
        cert, cert_mod.local_certificate(result, shield, args.path), source
    )
    if versions:
        print("versions differ from the certificate's (not a failure)")
    if found:
        more = f" (and {len(found) - 1} more)" if len(found) > 1 else ""
        sys.stderr.write(
            f"shieldkit: certificate {source} does not hold: {found[0].line()}{more}\n"
        )
        return 1
    print(f"certificate {source} re-checked: every field matches a fresh compositional check")
    return 0
