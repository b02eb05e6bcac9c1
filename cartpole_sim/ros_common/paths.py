"""Where a command may write: checked before anything starts, one line when it cannot."""
import os


def output_problem(path, kind="directory"):
    """Why ``path`` cannot be used as an output ``kind`` (``directory``: made or reused;
    ``file``: made, never overwritten), or None. Its nearest existing ancestor must be a
    directory this process may write into."""
    path = os.path.abspath(path)
    if os.path.lexists(path):
        if kind == "file":
            return "it exists (outputs are never overwritten)"
        if not os.path.isdir(path):
            return "it is a file, not a directory"
        return None if os.access(path, os.W_OK | os.X_OK) else "it is not writable"
    parent = os.path.dirname(path)
    while not os.path.lexists(parent):
        parent = os.path.dirname(parent)
    if not os.path.isdir(parent):
        return f"{parent} is a file, not a directory"
    if not os.access(parent, os.W_OK | os.X_OK):
        return f"{parent} is not writable"
    return None
