"""The smallest pendulum experiment that the end-to-end tests extend (60 training and 12
validation OCPs, one small SNN): a config's text and a way to write it."""

TINY_PENDULUM = """
system = "pendulum"
workers = 2
[data]
train_n = 60
validation_n = 12
[tracking]
settle_time = 1.0
[rerun]
successes_logged = 1
failures_logged = 2
[[models]]
id = "snn"
model = "snn"
hidden = [20]
max_epochs = 20
"""


def write_config(tmp_path, text: str, name: str = "tiny.toml"):
    """``text`` written to ``tmp_path / name``; returns the path."""
    path = tmp_path / name
    path.write_text(text)
    return path
