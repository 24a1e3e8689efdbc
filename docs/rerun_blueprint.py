"""Writes a Rerun blueprint (.rbl) laying out fql's telemetry: the robot, the paper's Figure 5 (buffer actions
against their background vectors), and the curves, on the `step` timeline. With --figure5 D, Figure 5 alone,
every one of D action dimensions (Humanoid-v4 has 17), the buffer's histogram above its background's.

    python docs/rerun_blueprint.py fql.rbl ["fql train" | fql_agent] [--figure5 D]
    rerun run.rrd fql.rbl            # or: rerun fql.rbl, then --rerun connect (or fql view RUN)
"""
import sys

import rerun.blueprint as rrb
import rerun.datatypes as rrd

# Curves over the whole run, not a window around the time cursor.
WHOLE_RUN = rrb.TimeAxis(view_range=rrd.TimeRange(start=rrd.TimeRangeBoundary.infinite(), end=rrd.TimeRangeBoundary.infinite()))


def curves(origin, name, contents="$origin/**"):
    return rrb.TimeSeriesView(origin=origin, contents=contents, name=name, axis_x=WHOLE_RUN)


def histograms(d, buffer_name, background_name):
    """Figure 5 for action dimension d: the buffer's histogram above its background vectors'."""
    return rrb.Vertical(
        rrb.BarChartView(origin=f"/actions/buffer/dim_{d}", name=buffer_name),
        rrb.BarChartView(origin=f"/actions/background/dim_{d}", name=background_name),
    )


def blueprint(dims=3):
    per_dim = [histograms(d, f"buffer actions, dim {d}", f"background vectors, dim {d}") for d in range(dims)]
    return rrb.Blueprint(
        rrb.Vertical(
            rrb.Horizontal(
                # Recordings of earlier versions drew MuJoCo's floor, which dwarfs the robot: the grid shows it.
                rrb.Spatial3DView(origin="/robot", contents=["+ /robot/**", "- /robot/floor"], name="robot (evaluation episodes, eval_frame)"),
                rrb.Spatial3DView(origin="/actions/cloud", name="buffer (blue) vs background (orange)"),
                *per_dim,
                column_shares=[2, 2] + [1] * dims,
            ),
            rrb.Grid(
                curves("/eval", "evaluation returns"),
                curves("/train", "training episode return", "/train/episode_return"),
                curves("/loss", "losses"),
                curves("/q", "mean Q"),
                curves("/friction", "friction diagnostic (E_B, E_H, theta)"),
                curves("/train", "steps/s", "/train/steps_per_s"),
                grid_columns=3,
            ),
            row_shares=[2, 3],
        ),
        rrb.TimePanel(timeline="step", play_state="following"),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
    )


def figure5(dims, columns=6):
    cells = [histograms(d, f"dim {d}: buffer", f"dim {d}: background") for d in range(dims)]
    return rrb.Blueprint(
        rrb.Grid(*cells, grid_columns=min(columns, dims)),
        rrb.TimePanel(timeline="step", play_state="following", state="collapsed"),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
    )


if __name__ == "__main__":
    args = sys.argv[1:]
    layout = blueprint()
    if "--figure5" in args:
        i = args.index("--figure5")
        layout = figure5(int(args[i + 1]))
        del args[i : i + 2]
    path = args[0] if args else "fql.rbl"
    app = args[1] if len(args) > 1 else "fql train"
    layout.save(app, path)
    print(path)
