"""A model that always fails, reachable as ``tests.e2e.labelling_models:broken`` (its pane must say why)."""


class BrokenModel:
    name = "broken"
    inputs = frozenset({"text"})

    def predict(self, points, *, text=None, image=None, boxes=None, knowledge=None, seed=0):
        raise ValueError("this model is broken on purpose")


def broken(**kwargs):
    return BrokenModel()
