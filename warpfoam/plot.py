"""Figures of a run's H5MD file: one PNG with what the file holds."""

from __future__ import annotations

import h5py
import numpy as np


def _series(obs, name):
    if name not in obs:
        return None
    return obs[name]["value"][()]


def contact_numbers_of(positions, radii, box_length, offset):
    """n_i by brute force with the Lees–Edwards minimum image (for plots)."""
    from .box import np_le_min_image

    n = np.zeros(len(positions), dtype=int)
    for start in range(0, len(positions), 512):
        block = positions[start:start + 512]
        d = np_le_min_image(block[:, None, :] - positions[None, :, :], box_length, offset)
        dist = np.linalg.norm(d, axis=-1)
        touch = dist < (radii[start:start + 512, None] + radii[None, :])
        touch[np.arange(len(block)), np.arange(start, start + len(block))] = False
        n[start:start + 512] = touch.sum(axis=1)
    return n


def draw_slab(ax, positions, radii, box_length, offset, contact_number, z0=None):
    """Bubbles cut by the plane z = z0, drawn with their true cut radius."""
    import matplotlib.pyplot as plt
    from matplotlib.collections import PatchCollection
    from matplotlib.patches import Circle

    L = box_length
    z0 = 0.5 * L if z0 is None else z0
    dz = positions[:, 2] - z0
    dz -= L * np.round(dz / L)
    cut = radii**2 - dz**2
    idx = np.nonzero(cut > 0)[0]
    patches, colours = [], []
    for i in idx:
        r = np.sqrt(cut[i])
        x, y = positions[i, 0], positions[i, 1]
        # periodic copies in x, and Lees–Edwards copies across the y faces
        for ky in (-1, 0, 1):
            for kx in (-1, 0, 1):
                cx, cy = x + kx * L + ky * offset, y + ky * L
                if -r < cx < L + r and -r < cy < L + r:
                    patches.append(Circle((cx, cy), r))
                    colours.append(contact_number[i])
    n_max = max(12, int(np.max(contact_number)) if len(contact_number) else 12)
    coll = PatchCollection(patches, cmap=plt.get_cmap("viridis", n_max + 1), edgecolor="k", linewidth=0.3)
    coll.set_array(np.asarray(colours, dtype=float))
    coll.set_clim(-0.5, n_max + 0.5)
    ax.add_collection(coll)
    ax.plot([0, L, L, 0, 0], [0, 0, L, L, 0], "k-", lw=0.8)
    ax.set_xlim(0, L)
    ax.set_ylim(0, L)
    ax.set_aspect("equal")
    ax.set_xlabel("x / <R>")
    ax.set_ylabel("y / <R>")
    return coll


def plot_file(path, png_path):
    """Write a PNG summarising the H5MD file at ``path``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from .h5md import shear_stress_entry

    with h5py.File(path, "r") as f:
        # the entry of the tensor that is the shear stress (files say which; older ones held τ[x, y])
        a, b = shear_stress_entry(f)
        obs = f["observables"]
        strain = _series(obs, "strain")
        rate = _series(obs, "shear_rate")
        record_step = obs["strain"]["step"][()] if "strain" in obs else None
        stress = _series(obs, "stress")
        contact = _series(obs, "stress_contact")
        dissipative = _series(obs, "stress_dissipative")
        n1, n2 = _series(obs, "n1"), _series(obs, "n2")
        energy = _series(obs, "energy_per_bubble")
        mean_n, var_n = _series(obs, "mean_contacts"), _series(obs, "contact_variance")
        max_force = _series(obs, "max_force")
        segment = _series(obs, "segment")
        stage = _series(obs, "stage")
        kinds = {int(k): f[f"parameters/protocol/{k}"].attrs["kind"] for k in f["parameters/protocol"]}
        pos = f["particles/bubbles/position"]
        radii = f["particles/bubbles/radius"][()]
        frame = None
        if pos["step"].shape[0]:
            frame = {
                "positions": pos["value"][-1].astype(np.float64),
                "box_length": float(f["particles/bubbles/box/edges/value"][-1][0, 0]),
                "offset": float(f["particles/bubbles/box/lees_edwards_offset/value"][-1]),
                "step": int(pos["step"][-1]),
                "contact_number": (f["particles/bubbles/contact_number/value"][-1]
                                   if "contact_number" in f["particles/bubbles"] else None),
            }
        title = (f"N = {int(f['parameters/system'].attrs['n_bubbles'])}, "
                 f"phi = {float(f['parameters/system'].attrs['gas_fraction'])}, "
                 f"law {f['parameters/law'].attrs['name']}")

    fig, axes = plt.subplots(2, 3, figsize=(15, 9))
    fig.suptitle(f"warpfoam: {path}\n{title}", fontsize=10)
    sheared = rate != 0 if rate is not None else None

    def vs_strain(ax, ys, labels, ylabel):
        if strain is None or sheared is None or not sheared.any():
            ax.text(0.5, 0.5, "no sheared records", ha="center", va="center", transform=ax.transAxes)
            ax.set_ylabel(ylabel)
            return
        for y, label in zip(ys, labels):
            if y is not None:
                # one line per segment, so that flow-curve rates are not joined
                for s in np.unique(segment[sheared]):
                    m = sheared & (segment == s)
                    ax.plot(strain[m], y[m], lw=1, label=label if s == np.unique(segment[sheared])[0] else None,
                            color=ax._colour_for(label))
        ax.set_xlabel("strain")
        ax.set_ylabel(ylabel)
        ax.legend(fontsize=8)
        ax.grid(alpha=0.3)

    colour_cycle = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for ax in axes.flat:
        table = {}
        ax._colour_for = lambda label, t=table: t.setdefault(label, colour_cycle[len(t) % len(colour_cycle)])

    if stress is not None:
        name = "tau_yx (traction)" if (a, b) == (1, 0) else "tau_xy (older files: tau[x,y])"
        vs_strain(axes[0, 0], [stress[:, a, b], contact[:, a, b], dissipative[:, a, b]],
                  [name, "contact part", "dissipative part"], "shear stress / (sigma/<R>)")
        vs_strain(axes[0, 1], [n1, n2], ["N1", "N2"], "normal stress difference / (sigma/<R>)")
    else:
        for ax in axes[0, :2]:
            ax.text(0.5, 0.5, "stress not recorded", ha="center", va="center", transform=ax.transAxes)
    if energy is not None:
        vs_strain(axes[0, 2], [energy], ["energy per bubble"], "energy / (sigma <R>^2)")
    else:
        axes[0, 2].text(0.5, 0.5, "energy not recorded", ha="center", va="center", transform=axes[0, 2].transAxes)
    if mean_n is not None:
        vs_strain(axes[1, 0], [mean_n, var_n], ["<n>", "mu2"], "contacts")
    else:
        axes[1, 0].text(0.5, 0.5, "contacts not recorded", ha="center", va="center", transform=axes[1, 0].transAxes)

    # snapshot
    ax = axes[1, 1]
    if frame is not None:
        n = frame["contact_number"]
        if n is None:
            n = contact_numbers_of(frame["positions"], radii, frame["box_length"], frame["offset"])
        coll = draw_slab(ax, frame["positions"], radii, frame["box_length"], frame["offset"], n)
        fig.colorbar(coll, ax=ax, label="contact number")
        ax.set_title(f"slab z = L/2 at step {frame['step']}", fontsize=9)
    else:
        ax.text(0.5, 0.5, "no configuration stored", ha="center", va="center", transform=ax.transAxes)

    # flow curve if there is one, else the relaxation
    ax = axes[1, 2]
    flow = [k for k, kind in kinds.items() if kind == "flow_curve"]
    if flow and stress is not None:
        rates, means, stds = [], [], []
        for s in np.unique(segment[np.isin(stage, flow)]):
            m = segment == s
            rates.append(abs(rate[m][0]))
            means.append(-np.mean(stress[m, a, b]))
            stds.append(np.std(stress[m, a, b]))
        order = np.argsort(rates)
        ax.errorbar(np.array(rates)[order], np.array(means)[order], yerr=np.array(stds)[order], fmt="o-", capsize=3)
        ax.set_xscale("log")
        if np.all(np.array(means) > 0):
            ax.set_yscale("log")
        ax.set_xlabel("shear rate * tau_d")
        ax.set_ylabel("-<tau_yx> / (sigma/<R>)" if (a, b) == (1, 0) else "-<tau_xy> / (sigma/<R>)")
        ax.set_title("flow curve", fontsize=9)
        ax.grid(alpha=0.3)
    elif max_force is not None and record_step is not None:
        relax = np.isin(stage, [k for k, kind in kinds.items() if kind == "equilibrate"])
        if relax.any():
            # relaxation on its own axis: its steps, not physical time (it has none)
            for s in np.unique(segment[relax]):
                m = segment == s
                ax.semilogy(record_step[m] - record_step[m][0], max_force[m], lw=1, label=f"stage {stage[m][0]}")
            ax.set_xlabel("relaxation step")
            ax.set_ylabel("max |F_i| / F0 (sampled at records)")
            ax.set_title("equilibration", fontsize=9)
            ax.grid(alpha=0.3)
        else:
            ax.semilogy(strain, max_force, lw=1)
            ax.set_xlabel("strain")
            ax.set_ylabel("max |F_i| / F0")
    else:
        ax.axis("off")
    for ax in axes.flat:
        if not ax.lines and not ax.collections and ax.texts:
            ax.set_axis_off()  # a panel that only says what is missing
    fig.tight_layout()
    fig.savefig(png_path, dpi=110)
    plt.close(fig)
    return png_path
