"""PNG figures of an experiment (matplotlib, headless)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402


def _save(fig, path: Path, rect=None) -> Path:
    fig.tight_layout(rect=rect)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def predicted_state_map(axes_values: tuple[np.ndarray, np.ndarray], maps: dict[str, np.ndarray],
                        path: Path, *, xlabel: str, ylabel: str, what: str) -> Path:
    """One heat map per model of a predicted scalar over a 2-D parameter grid (paper Fig. 1b/1d).

    ``maps[id]`` has shape (len(axes_values[1]), len(axes_values[0])).
    """
    fig, axs = plt.subplots(1, len(maps), figsize=(5 * len(maps), 4), squeeze=False)
    a, b = axes_values
    vmin = min(float(np.nanmin(m)) for m in maps.values())
    vmax = max(float(np.nanmax(m)) for m in maps.values())
    for ax, (name, m) in zip(axs[0], maps.items(), strict=True):
        im = ax.pcolormesh(a, b, m, shading="auto", cmap="twilight_shifted", vmin=vmin, vmax=vmax)
        ax.set_title(f"{name}: predicted {what}")
        ax.set_xlabel(xlabel)
        ax.set_ylabel(ylabel)
        fig.colorbar(im, ax=ax)
    return _save(fig, path)


def clustered_samples(P: np.ndarray, labelings: dict[str, np.ndarray], path: Path, *,
                      xlabel: str, ylabel: str) -> Path:
    """Training parameters coloured by cluster, one panel per clustering (paper Fig. 1c)."""
    fig, axs = plt.subplots(1, len(labelings), figsize=(4.5 * len(labelings), 4), squeeze=False)
    for ax, (name, lab) in zip(axs[0], labelings.items(), strict=True):
        ax.scatter(P[:, 0], P[:, 1], c=lab, cmap="tab10", s=6, vmin=0, vmax=9)
        ax.set_title(f"{name} ({len(np.unique(lab))} clusters)")
        ax.set_xlabel(xlabel)
        ax.set_ylabel(ylabel)
    return _save(fig, path)


def final_state_errors(errors: dict[str, np.ndarray], tolerance: float, path: Path) -> Path:
    """Distribution of the tracked final-state error per model (paper Fig. 3b), log scale."""
    fig, ax = plt.subplots(figsize=(max(6, 1.1 * len(errors)), 4))
    names = list(errors)
    data = [np.clip(np.nan_to_num(errors[n], nan=1e3, posinf=1e3), 1e-6, 1e3) for n in names]
    ax.boxplot(data, showfliers=True, flierprops={"markersize": 2})
    ax.set_xticks(range(1, len(names) + 1), names, rotation=30, ha="right")
    ax.set_yscale("log")
    ax.axhline(tolerance, color="tab:red", lw=1, ls="--", label=f"success tolerance {tolerance:g}")
    ax.set_ylabel("final-state error after tracking")
    ax.legend(loc="upper right")
    return _save(fig, path)


def success_bars(rows: list[dict], path: Path, *, title: str) -> Path:
    """Success count per model beside the paper's (when a row has one), the authors' code's (its
    published rate times n, likewise) and the oracle's, each bar labelled with its count; the
    legend names only what is drawn."""
    fig, ax = plt.subplots(figsize=(max(6, 1.3 * len(rows)), 4))
    x = np.arange(len(rows))
    bars = {"trajmoe": [r["success"] for r in rows]}
    if any(r.get("paper_success") is not None for r in rows):
        bars["paper"] = [r.get("paper_success") or 0 for r in rows]
    if any(r.get("authors_code_success_rate") is not None for r in rows):
        bars["authors' code"] = [round((r.get("authors_code_success_rate") or 0) * r["n"])
                                 for r in rows]
    width = 0.8 / len(bars)
    for i, (label, values) in enumerate(bars.items()):
        drawn = ax.bar(x + (i - (len(bars) - 1) / 2) * width, values, width, label=label,
                       alpha=1.0 if i == 0 else 0.6)
        ax.bar_label(drawn, labels=[str(v) if v else "" for v in values], fontsize=7,
                     rotation=90, padding=2)
    if rows and rows[0].get("oracle_success") is not None:
        ax.axhline(rows[0]["oracle_success"], color="k", lw=1, ls=":", label="oracle")
    if rows:
        ax.set_ylim(0, 1.25 * rows[0]["n"])
    ax.set_xticks(x, [r["id"] for r in rows], rotation=30, ha="right")
    ax.set_ylabel(f"success out of {rows[0]['n'] if rows else 0}")
    ax.set_title(title)
    ax.legend(loc="upper left", ncol=len(bars) + 1, fontsize=8)
    return _save(fig, path)


def found_groups(P: np.ndarray, groups: np.ndarray, path: Path, *, xlabel: str, ylabel: str,
                 axes: tuple[int, int] = (0, 1), reference: np.ndarray | None = None,
                 reference_title: str = "system labels",
                 regions: np.ndarray | None = None) -> Path:
    """The groups ``clustering="auto"`` found, on the plane of two parameter axes (pendulum:
    (θ0, ω0)); with ``reference`` labels of the same samples, a panel of those beside it, and
    with ``regions`` (:func:`moe.clustering.over_split`), a panel of the regions it merged."""
    panels = {} if reference is None else {reference_title: (reference, "groups")}
    if regions is not None:
        panels["before merging"] = (regions, "regions")
    panels["auto"] = (groups, "groups")
    fig, axs = plt.subplots(1, len(panels), figsize=(4.5 * len(panels), 4), squeeze=False)
    i, j = axes
    for ax, (name, (lab, unit)) in zip(axs[0], panels.items(), strict=True):
        k = int(lab.max()) + 1
        cmap = "tab10" if k <= 10 else "tab20"
        ax.scatter(P[:, i], P[:, j], c=lab % 20, cmap=cmap, s=6, vmin=0, vmax=9 if k <= 10 else 19)
        ax.set_title(f"{name} ({len(np.unique(lab))} {unit})")
        ax.set_xlabel(xlabel)
        ax.set_ylabel(ylabel)
    return _save(fig, path)


def obstacle_circles(system) -> list[tuple[float, float, float]]:
    """(x, y, radius) of the system's cylinder and sphere obstacle geoms, seen from above."""
    import mujoco

    model = system.model()
    data = mujoco.MjData(model)
    mujoco.mj_kinematics(model, data)  # obstacles on bodies: where the default pose puts them
    out = []
    for name in system.obstacle_geoms:
        g = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, name)
        if int(model.geom_type[g]) in (int(mujoco.mjtGeom.mjGEOM_CYLINDER),
                                       int(mujoco.mjtGeom.mjGEOM_SPHERE)):
            x, y, _ = data.geom_xpos[g]
            out.append((float(x), float(y), float(model.geom_size[g, 0])))
    return out


def paths_through_obstacles(paths: np.ndarray, circles, samples: int = 8) -> np.ndarray:
    """(n,) whether each planar path (n, knots, 2), linear between knots, enters a circle (the
    obstacle itself: a path outside it may still bring the vehicle's body into contact)."""
    s = np.linspace(0.0, 1.0, samples, endpoint=False)
    dense = paths[:, :-1, None] + s[None, None, :, None] * np.diff(paths, axis=1)[:, :, None]
    dense = np.concatenate([dense.reshape(len(paths), -1, 2), paths[:, -1:]], axis=1)
    hit = np.zeros(len(paths), dtype=bool)
    for x, y, r in circles:
        hit |= (np.hypot(dense[..., 0] - x, dense[..., 1] - y) < r).any(axis=1)
    return hit


def predicted_paths(paths: dict[str, np.ndarray], circles, path: Path, *, xlabel: str,
                    ylabel: str) -> Path:
    """Predicted paths seen from above, one panel per model, with the obstacles; paths that
    cut through an obstacle are red and counted in the title."""
    fig, axs = plt.subplots(1, len(paths), figsize=(4.5 * len(paths), 5), squeeze=False)
    for ax, (name, xy) in zip(axs[0], paths.items(), strict=True):
        cut = paths_through_obstacles(xy, circles)
        for p, bad in zip(xy, cut, strict=True):
            ax.plot(p[:, 0], p[:, 1], color="tab:red" if bad else "tab:blue",
                    lw=1.2 if bad else 0.6, alpha=0.9 if bad else 0.4, zorder=3 if bad else 2)
        for x, y, r in circles:
            ax.add_patch(plt.Circle((x, y), r, color="0.3", zorder=4))
        ax.set_aspect("equal")
        ax.set_title(f"{name}: {int(cut.sum())} of {len(xy)} cut through an obstacle")
        ax.set_xlabel(xlabel)
        ax.set_ylabel(ylabel)
    return _save(fig, path)


def predicted_classes(P: np.ndarray, classes: dict[str, np.ndarray], path: Path, *,
                      xlabel: str, ylabel: str, class_name=None) -> Path:
    """Initial states coloured by the expert class a model's gate picks (or the true class),
    one panel per model."""
    fig, axs = plt.subplots(1, len(classes), figsize=(4.8 * len(classes), 4.2), squeeze=False)
    values = np.unique(np.concatenate(list(classes.values())))
    colours = {v: plt.get_cmap("tab10")(i % 10) for i, v in enumerate(values)}
    for ax, (name, c) in zip(axs[0], classes.items(), strict=True):
        for v in values:
            m = c == v
            if m.any():
                label = class_name(int(v)) if class_name is not None else str(int(v))
                ax.scatter(P[m, 0], P[m, 1], s=5, color=colours[v], label=f"{label} ({m.sum()})")
        ax.set_title(name)
        ax.set_xlabel(xlabel)
        ax.set_ylabel(ylabel)
        ax.legend(fontsize=7, markerscale=2, loc="best")
    return _save(fig, path)


def system_figures(cfg, system, train, models: dict, out: Path, val=None) -> dict[str, str]:
    """The figures ``system.figures`` asks for (none when it is None), over its parameter plane
    (the other parameters at the middle of the sampling box):

    - ``fig1_theta_f.png``: the predicted final value of state ``final_state`` (divided by
      ``final_scale``) of the config's first SNN row and first custom MoE row (paper Fig. 1b/d);
    - ``fig1c_clusters.png``: the training states coloured by the system's expert labels and by
      each MoE row's own labels, one panel per distinct labeling (paper Fig. 1c);
    - with ``paths`` and the validation set ``val``: ``fig_paths.png``, the paths the first SNN
      and first custom MoE predict from 300 validation states, seen from above with the
      obstacles, and ``fig_predicted_class.png``, the validation states coloured by their true
      expert class and by the class the first custom MoE's gate picks.
    """
    spec = system.figures
    if spec is None:
        return {}
    files = {}
    i, j = spec.plane
    names = system.state_names
    xlabel, ylabel = f"{names[i]}0", f"{names[j]}0"
    lo, hi = np.asarray(system.sampling.lower), np.asarray(system.sampling.upper)
    if spec.final_state is not None:
        a, b = np.linspace(lo[i], hi[i], 181), np.linspace(lo[j], hi[j], 81)
        A, B = np.meshgrid(a, b)
        grid = np.tile((lo + hi) / 2, (A.size, 1))
        grid[:, i], grid[:, j] = A.ravel(), B.ravel()
        index = (system.n_knots - 1) * system.nx + spec.final_state  # in the trajectory vector
        first_snn = next((m.id for m in cfg.models if m.model == "snn"), None)
        first_custom = next((m.id for m in cfg.models if m.clustering == "custom"), None)
        maps = {mid: models[mid].predict(grid)[:, index].reshape(B.shape) / spec.final_scale
                for mid in (first_snn, first_custom) if mid in models}
        if maps:
            files["theta_f"] = str(predicted_state_map(
                (a, b), maps, out / "fig1_theta_f.png", xlabel=xlabel, ylabel=ylabel,
                what=spec.final_label or f"{names[spec.final_state]}f"))
    labelings = {"custom (expert labels)": train.labels[train.converged]}
    for mid, model in models.items():
        labels = getattr(model, "labels_", None)
        if labels is not None and not any(np.array_equal(labels, seen)
                                          for seen in labelings.values()):
            labelings[mid] = labels
    files["clusters"] = str(clustered_samples(
        train.P[train.converged][:, [i, j]], labelings, out / "fig1c_clusters.png",
        xlabel=xlabel, ylabel=ylabel))
    if spec.paths is not None and val is not None:
        files.update(_path_figures(cfg, system, train, val, models, out, xlabel, ylabel))
    auto = next((m.id for m in cfg.models if m.clustering == "auto" and m.id in models), None)
    if auto is not None:
        from moe.clustering import over_split

        P, Z = train.P[train.converged], train.Z[train.converged]
        files["auto_groups"] = str(found_groups(
            P, models[auto].labels_, out / "fig1c_auto_groups.png", xlabel=xlabel,
            ylabel=ylabel, axes=(i, j), reference=train.labels[train.converged],
            reference_title="expert labels", regions=over_split(P, Z)))
    return files


def _path_figures(cfg, system, train, val, models: dict, out: Path, xlabel: str, ylabel: str):
    spec = system.figures
    first_snn = next((m.id for m in cfg.models if m.model == "snn"), None)
    first_custom = next((m.id for m in cfg.models if m.labeling == "expert"), None)
    solved = np.flatnonzero(val.converged)
    shown = solved[np.random.default_rng(cfg.seed).permutation(len(solved))[:300]]
    a, b = spec.paths
    paths = {"exact": system.unpack(val.Z[shown])[0][..., [a, b]]}
    for mid in (first_snn, first_custom):
        if mid in models:
            paths[mid] = system.unpack(models[mid].predict(val.P[shown]))[0][..., [a, b]]
    names = system.state_names
    files = {"paths": str(predicted_paths(paths, obstacle_circles(system), out / "fig_paths.png",
                                          xlabel=names[a], ylabel=names[b]))}
    classes = {"exact solution's class": system.classes(val.Z[solved])}
    model = models.get(first_custom)
    trained = np.unique(system.classes(train.Z[train.converged]))  # expert k: the k-th class
    if model is not None and model.n_experts_ == len(trained):
        classes[f"{first_custom}: the gate's pick"] = trained[model.predict_expert(val.P[solved])]
    i, j = spec.plane
    files["predicted_class"] = str(predicted_classes(
        val.P[solved][:, [i, j]], classes, out / "fig_predicted_class.png", xlabel=xlabel,
        ylabel=ylabel, class_name=spec.class_name))
    return files


def robustness_curves(report: dict, studies, path: Path, system_name: str) -> Path:
    """Success against each family's value, one panel per family, one line per source (the
    oracle dashed black), the in-range values shaded."""
    n = len(studies)
    cols = min(n, 3)
    rows = -(-n // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 3.2 * rows), squeeze=False)
    for ax, st in zip(axes.ravel(), studies, strict=False):
        name = st.family.name
        ax.axvspan(*st.in_range, color="0.92", zorder=0, label="in-range")
        for src in report["sources"]:
            pts = sorted((r["value"], r["success"] / r["n"]) for r in report["per_value"]
                         if r["family"] == name and r["source"] == src and r["n"])
            nom = report["splits"][src]["nominal"]
            pts = sorted(pts + [(st.family.nominal, nom["success"] / max(nom["n"], 1))])
            x, y = zip(*pts, strict=True)
            style = dict(color="k", linestyle="--", linewidth=2) if src == "oracle" else {}
            ax.plot(x, y, marker=".", label=src, **style)
        ax.set_title(name, fontsize=10)
        ax.set_xlabel(f"{name} ({st.family.unit})")
        ax.set_ylabel("success")
        ax.set_ylim(-0.02, 1.02)
        ax.grid(alpha=0.3)
    for ax in axes.ravel()[n:]:
        ax.axis("off")
    # the legend where it hides no curve: an empty panel, else below the panels
    handles, labels = axes.ravel()[0].get_legend_handles_labels()
    if n < rows * cols:
        axes.ravel()[n].legend(handles, labels, fontsize=9, loc="center")
    else:
        fig.legend(handles, labels, fontsize=8, loc="lower center",
                   ncol=min(len(labels), 6), bbox_to_anchor=(0.5, 0.0))
    fig.suptitle(f"{system_name}: success under perturbed physics (planned with the nominal "
                 "model)")
    below = 0.0 if n < rows * cols else 0.06 * (1 + (len(labels) > 6)) / rows
    return _save(fig, path, rect=(0, below, 1, 1))
