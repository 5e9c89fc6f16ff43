"""``pagtm methods`` and ``cache``: what is registered, and what pagtm keeps on disk."""

from __future__ import annotations

import click

from ..merging import registry


@click.command("methods")
def methods_cmd():
    """Every registered method with its options, their types and published defaults."""
    from ..merging.config import SHARED, SHARED_OPTIONS

    for name in registry.names():
        cls = registry.method_class(name)
        module = cls.__module__
        origin = "" if module.startswith("pagtm.") else f"  (from {module})"
        shared = ", ".join(f"{k}={cls.defaults.get(k, opt.default)}" for k, opt in SHARED.items())
        click.echo(f"{name}: {cls.display_name()}{origin}; {shared}")
        for key, opt in cls.options.items():
            click.echo(f"  --opt {key}=...  {opt.describe()}" + (f"; {opt.doc}" if opt.doc else ""))
    click.echo("every method also takes: " + ", ".join(sorted(SHARED_OPTIONS - {"record"}))
               + " (tokens_per_layer: an int or a list, one per block, instead of --r)")


@click.group("cache")
def cache_group() -> None:
    """The descriptor and weights cache ($PAGTM_CACHE, default ~/.cache/pagtm)."""


def _mb(n: int) -> str:
    return f"{n / 1e6:.1f} MB"


@cache_group.command("info")
def cache_info_cmd():
    """Where the cache is, what it holds and how big it is."""
    from ..cache import MANIFEST, cache_dir, cache_summary
    from ..vpr.cache import CACHE_FORMAT, package_version

    s = cache_summary(cache_dir())
    state = "" if s["exists"] else " (empty: nothing cached yet)"
    if s["exists"] and not s["marked"]:
        state = " (not marked as a pagtm cache: pagtm has stored nothing here yet)"
    click.echo(f"location: {s['location']}{state}")
    click.echo(f"keys: image contents + settings + pagtm {package_version()} + cache format {CACHE_FORMAT}")
    for kind, k in sorted(s["kinds"].items()):
        click.echo(f"  {kind}: {k['entries']} entries, {_mb(k['bytes'])}")
    for w in s["weights"]:
        click.echo(f"  weights {w['file']}: {_mb(w['bytes'])}")
    for d in s["datasets"]:
        click.echo(f"  downloaded dataset {d['folder']}: {_mb(d['bytes'])}")
    if s["partial"]:
        click.echo(f"  temporary files of interrupted writes: {s['partial']}")
    if s["changed"]:
        click.echo(f"  files pagtm wrote that changed since (kept, never deleted): {len(s['changed'])}, e.g. "
                   f"{s['changed'][0]}")
    if s["other_bytes"]:
        click.echo(f"  files pagtm did not write (never deleted): {_mb(s['other_bytes'])}")
    click.echo(f"total: {_mb(s['total_bytes'])}; `pagtm cache clear` removes the descriptors and converted weights "
               f"listed in {MANIFEST} (--data also the downloaded datasets)")


@cache_group.command("clear")
@click.option("--data", "include_data", is_flag=True, help="also delete datasets downloaded into the cache")
def cache_clear_cmd(include_data):
    """Delete what pagtm cached (recomputed when next needed); nothing pagtm did not write."""
    from ..cache import cache_dir, clear_cache

    root = cache_dir()
    freed = clear_cache(root, include_data)
    click.echo(f"cleared {root}: freed {_mb(freed)}")


COMMANDS = [methods_cmd, cache_group]
