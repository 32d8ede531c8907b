"""The graded code's process: the exercise checks' call harness (see tests/exercises.py).

`python -I -S tests/sandbox.py GRADED HELPERS SITE` imports nothing but what those three folders
hold: GRADED the student's four modules (copies, by content), HELPERS the toy environment of the
tests, SITE the third-party packages (numpy, pymunk and what they need, without the project's
own installed package). It reads calls on stdin and writes their results on stdout, each frame
a JSON header and the bytes of its arrays of numbers (see `write_frame`; no pickle). The checks
run in the grader's process and judge only the values sent back, so nothing the graded code does
here (to numpy, to a test module, to this file) reaches a verdict.

    call(module, function, *args) -> its result, the attributes its object is declared to
    set (a method's "outputs"), and which argument arrays it changed in place, sent back as
    arrays (see `Encoder`): a function (or a method, "Class.name", with its object first) of
    one of the graded modules. The objects given are the sandbox's own copies; nothing else of
    them comes back.

Standard library and numpy only; the grader imports this file too, for the same encoding.
"""

import importlib
import json
import os
import struct
import sys
import types

MODULES = ("ailrs", "highway", "lidar", "expert")
OBJECT_MODULES = MODULES + ("toy_env",)   # objects of these classes travel as their state
PACKAGES = ("numpy", "pymunk")            # imported first, before the graded modules


# ------------------------------------------------------------------ frames
# A frame: its header's length (8 bytes, big-endian), the header (JSON: "meta", and each array's
# dtype and shape), then the arrays' bytes one after the other. Only numbers and booleans
# travel as arrays: nothing in a frame is ever unpickled or run.
NUMBER_KINDS = "biufc"
FRAME_BYTES = 1 << 30


def write_frame(fd, meta, arrays):
    import numpy as np
    arrays = [np.asarray(a) for a in arrays]   # tobytes() is in C order whatever the layout
    header = json.dumps({"meta": meta, "arrays": [[a.dtype.str, list(a.shape)] for a in arrays]})
    data = [struct.pack(">Q", len(header)), header.encode()] + [a.tobytes() for a in arrays]
    data = b"".join(data)
    while data:
        data = data[os.write(fd, data):]


def read_exactly(fd, size, wait=None):
    """`size` bytes from fd; `wait()` is called before each read (it raises when the grader's
    time is up); EOFError when the other side closed."""
    chunks, left = [], size
    while left:
        if wait is not None:
            wait()
        chunk = os.read(fd, min(left, 1 << 20))
        if not chunk:
            raise EOFError("the other process closed its end")
        chunks.append(chunk)
        left -= len(chunk)
    return b"".join(chunks)


def read_frame(fd, wait=None):
    """(meta, arrays) of the next frame; ValueError for one that is not a frame of numbers."""
    import numpy as np
    (size,) = struct.unpack(">Q", read_exactly(fd, 8, wait))
    if size > FRAME_BYTES:
        raise ValueError(f"a header of {size} bytes (at most {FRAME_BYTES})")
    header = json.loads(read_exactly(fd, size, wait).decode())
    arrays, total = [], 0
    for dtype, shape in header["arrays"]:
        dtype = np.dtype(dtype)
        if dtype.kind not in NUMBER_KINDS or not all(type(n) is int and n >= 0 for n in shape):
            raise ValueError(f"an array of {dtype} {shape} is not one of numbers")
        arrays.append((dtype, shape, int(np.prod(shape, dtype=np.int64)) * dtype.itemsize))
        total += arrays[-1][2]
    if total > FRAME_BYTES:
        raise ValueError(f"arrays of {total} bytes (at most {FRAME_BYTES})")
    data, out, offset = read_exactly(fd, total, wait), [], 0
    for dtype, shape, nbytes in arrays:
        out.append(np.frombuffer(data, dtype, nbytes // dtype.itemsize, offset).reshape(shape))
        offset += nbytes
    return header["meta"], out


# ------------------------------------------------------------------ values as JSON and arrays
class Encoder:
    """A value as JSON with its arrays apart. An array or object met twice is sent once (so
    aliasing survives); `known` maps id() of objects the other side already holds to their
    references (a result that is an argument comes back as that argument)."""

    def __init__(self, known=None, callbacks=False, scenes=None):
        self.arrays, self.objects, self.callbacks = [], [], []
        self.memo, self.keep, self.known = {}, [], dict(known or {})
        self.allow_callbacks, self.scenes = callbacks, scenes or {}

    def __call__(self, value):
        import numpy as np
        if id(value) in self.known:
            return self.known[id(value)]
        if id(value) in self.memo:
            return self.memo[id(value)]
        if value is None or isinstance(value, (bool, str)):
            return value
        if type(value) is int:
            return value
        if type(value) is float:   # repr: every digit, and nan or inf, which JSON lacks
            return {"float": repr(value)}
        if isinstance(value, np.generic):
            self.arrays.append(np.asarray(value))
            return {"scalar": len(self.arrays) - 1}
        if isinstance(value, np.ndarray):
            if value.dtype.hasobject:
                raise TypeError("an array of Python objects cannot be sent")
            self.arrays.append(value)
            return self._remember(value, {"array": len(self.arrays) - 1})
        if isinstance(value, (list, tuple)):
            return {"list" if isinstance(value, list) else "tuple": [self(v) for v in value]}
        if isinstance(value, dict):
            if not all(isinstance(k, str) for k in value):
                raise TypeError("a dict with keys that are not text cannot be sent")
            return {"dict": [[k, self(v)] for k, v in value.items()]}
        if isinstance(value, np.random.Generator):
            return self._remember(value, {"generator": self(value.bit_generator.state)})
        kind = type(value)
        if kind.__module__ == "pymunk.shape_filter" or kind.__name__ == "ShapeFilter":
            return {"filter": [int(value.group), int(value.categories), int(value.mask)]}
        if kind.__name__ == "Space" and kind.__module__.startswith("pymunk"):
            if id(value) in self.scenes:   # a highway's space travels as how to make it
                return self._remember(value, {"scene": id(value),
                                              "recipe": self(self.scenes[id(value)])})
            return self._remember(value, {"space": id(value), "shapes": _shapes(value)})
        if isinstance(value, (types.FunctionType, types.MethodType, types.BuiltinFunctionType)):
            if not self.allow_callbacks:
                raise TypeError("a function cannot be sent back")
            self.callbacks.append(value)
            return {"callback": len(self.callbacks) - 1}
        if kind.__module__ in OBJECT_MODULES and hasattr(value, "__dict__"):
            self.objects.append(value)
            reference = self._remember(value, {"object": len(self.objects) - 1})
            state = {}
            for name, attribute in vars(value).items():
                try:
                    state[name] = self(attribute)
                except TypeError:   # e.g. a handle into a C library: the other side has its own
                    continue
            return {"object": reference["object"],
                    "class": f"{kind.__module__}.{kind.__qualname__}", "state": state}
        raise TypeError(f"a {kind.__module__}.{kind.__qualname__} cannot be sent")

    def _remember(self, value, reference):
        self.memo[id(value)] = reference
        self.keep.append(value)
        return reference


def _shapes(space):
    """The shapes of a pymunk Space as plain data, in world coordinates."""
    out = []
    for shape in space.shapes:
        common = {"radius": float(shape.radius), "sensor": bool(shape.sensor),
                  "filter": [int(shape.filter.group), int(shape.filter.categories),
                             int(shape.filter.mask)]}
        body = shape.body
        if hasattr(shape, "get_vertices"):
            common["poly"] = [list(body.local_to_world(v)) for v in shape.get_vertices()]
        elif hasattr(shape, "a") and hasattr(shape, "b"):
            common["segment"] = [list(body.local_to_world(shape.a)),
                                 list(body.local_to_world(shape.b))]
        else:
            common["circle"] = list(body.local_to_world(shape.offset))
        out.append(common)
    return out


class Decoder:
    """The inverse of `Encoder`: `arrays` the frame's arrays; `resolve(name)` the class of an
    object; `held` the references of objects this side sent (an argument coming back);
    `callback(k)` a function that calls the other side's k-th callback."""

    def __init__(self, arrays, resolve, held=None, callback=None, construct=False):
        self.arrays, self.resolve, self.held = arrays, resolve, held or {}
        self.callback, self.cache, self.construct = callback, {}, construct

    def _make(self, cls, state):
        """A bare object of `cls`; in the sandbox (`construct`), one made by its constructor
        when its state names every parameter, so that what it holds that cannot travel (a
        lidar's C handle) is made here too."""
        if self.construct:
            import inspect
            parameters = [p for p in inspect.signature(cls.__init__).parameters.values()][1:]
            names = [p.name for p in parameters]
            if all(p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY) for p in parameters) \
                    and all(name in state for name in names):
                return cls(**{name: state[name] for name in names})
        return cls.__new__(cls)

    def __call__(self, value):
        import numpy as np
        if value is None or isinstance(value, (bool, int, str)):
            return value
        (kind, body), *rest = value.items()
        if kind == "float":
            return float(body)
        if kind == "held":
            return self.held[tuple(body)]
        if kind == "scalar":
            return self.arrays[body][()]
        if kind == "array":
            if ("array", body) not in self.cache:
                self.cache["array", body] = np.array(self.arrays[body])   # writable, its own
            return self.cache["array", body]
        if kind == "list":
            return [self(v) for v in body]
        if kind == "tuple":
            return tuple(self(v) for v in body)
        if kind == "dict":
            return {k: self(v) for k, v in body}
        if kind == "generator":
            if ("generator", id(value)) not in self.cache:
                state = self(body)
                bit_generator = getattr(np.random, state["bit_generator"])()
                bit_generator.state = state
                self.cache["generator", id(value)] = np.random.Generator(bit_generator)
            return self.cache["generator", id(value)]
        if kind == "filter":
            import pymunk
            return pymunk.ShapeFilter(group=body[0], categories=body[1], mask=body[2])
        if kind == "space":
            if ("space", body) not in self.cache:
                self.cache["space", body] = _space(dict(rest)["shapes"])
            return self.cache["space", body]
        if kind == "scene":
            if ("scene", body) not in self.cache:   # (the env kept: its space is its own)
                self.cache["scene", body] = highway_scene(**self(dict(rest)["recipe"]))
            return self.cache["scene", body][1]
        if kind == "callback":
            return self.callback(body)
        if kind == "object":
            if ("object", body) not in self.cache:
                if not rest:
                    raise ValueError(f"object {body} is referred to before it is sent")
                cls = self.resolve(dict(rest)["class"])
                state = {k: self(v) for k, v in dict(rest)["state"].items()}
                self.cache["object", body] = obj = self._make(cls, state)
                obj.__dict__.update(state)
            return self.cache["object", body]
        raise ValueError(f"unknown value kind {kind!r}")


# ------------------------------------------------------------------ the sandbox's side
def _graded_class(name):
    module, _, qualname = name.partition(".")
    if module not in OBJECT_MODULES:
        raise ValueError(f"no class {name} here")
    target = importlib.import_module(module)
    for part in qualname.split("."):
        target = getattr(target, part)
    return target


def _space(shapes):
    """A static pymunk Space of `shapes` (plain data, see `_shapes`), in their order."""
    import pymunk
    space = pymunk.Space()
    for shape in shapes:
        if "poly" in shape:
            made = pymunk.Poly(space.static_body, shape["poly"], radius=shape["radius"])
        elif "segment" in shape:
            made = pymunk.Segment(space.static_body, *shape["segment"], shape["radius"])
        else:
            made = pymunk.Circle(space.static_body, shape["radius"], shape["circle"])
        made.filter = pymunk.ShapeFilter(*shape["filter"])
        made.sensor = shape["sensor"]
        space.add(made)
    return space


def highway_scene(config, seed, actions):
    """(env, its space): a `highway.Highway(**config)` reset with `seed`, then stepped by
    `actions`; the space a check's LIDAR looks into. The same recipe makes the same space,
    bit for bit, in the checks' process (its own highway.py) and here (the copy's)."""
    import highway
    env = highway.Highway(**config)
    env.reset(seed=seed)
    for action in actions:
        _, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:   # the episode ended here: the scene is this one
            break
    return env, env.batch.world.spaces[0]


_FOUND_IN_GRADED = {}   # a module's file -> (device, inode) of it when it was found in GRADED


def _foreign(graded):
    """(name, file) of a graded module imported from outside `graded`, or None. A file found
    there is looked up again (its real path) only when what it names changes (os.stat follows a
    link put in its place): one stat a module a call, not a walk of the path."""
    for name in MODULES:
        module = sys.modules.get(name)
        if module is not None:
            file = getattr(module, "__file__", None)
            if not file:
                return [name, str(file)]
            try:
                info = os.stat(file)
                identity = (info.st_dev, info.st_ino)
            except OSError:
                identity = None
            if identity is not None and _FOUND_IN_GRADED.get(file) == identity:
                continue
            if os.path.dirname(os.path.realpath(file)) != graded:
                return [name, str(file)]
            if identity is not None:
                _FOUND_IN_GRADED[file] = identity
    return None


def _call(request, arrays, reply_fd, request_fd, graded):
    import numpy as np

    def callback(k):
        def run(*args):
            encode = Encoder()
            write_frame(reply_fd, {"callback": k, "args": encode(args)}, encode.arrays)
            meta, back = read_frame(request_fd)
            if "raised" in meta:
                raise RuntimeError(meta["raised"][1])
            return Decoder(back, _graded_class)(meta["result"])
        return run

    decode = Decoder(arrays, _graded_class, callback=callback, construct=True)
    args, kwargs = decode(request["args"]), decode(request["kwargs"])
    module_name, qualname = request["call"]
    if module_name not in MODULES:
        raise ValueError(f"{module_name} is not a graded module")
    target = importlib.import_module(module_name)
    foreign = _foreign(graded)
    if foreign:
        return {"foreign": foreign}, []
    for part in qualname.split("."):
        target = getattr(target, part)
    inputs = {key: value.copy() for key, value in decode.cache.items() if key[0] == "array"}
    try:
        result = target(*args, **kwargs)
    except Exception as error:   # the check decides what an error means
        return {"raised": [type(error).__name__, str(error)]}, []
    foreign = _foreign(graded)
    if foreign:
        return {"foreign": foreign}, []
    # What comes back: the result, the attributes of its object (args[0]) that a method is
    # declared to set (request["outputs"]), and which argument arrays changed in place; an
    # argument (array or object) met again is sent as a reference to the check's own.
    known = {id(value): {"held": [kind, key]} for (kind, key), value in decode.cache.items()
             if kind in ("array", "object")}
    encode = Encoder(known)
    changed = [str(key[1]) for key, before in inputs.items()
               if not np.array_equal(decode.cache[key], before, equal_nan=True)]
    outputs = {name: encode(getattr(args[0], name, None)) for name in request["outputs"]}
    return {"changed": changed, "outputs": outputs, "result": encode(result)}, encode.arrays


def main(graded, helpers, site):
    request_fd, reply_fd = os.dup(0), os.dup(1)
    null = os.open(os.devnull, os.O_RDONLY)
    os.dup2(null, 0)
    os.dup2(2, 1)                       # the graded code's prints go to stderr, not the replies
    # Under -I -S the path is the standard library's alone (and, before Python 3.11, this
    # file's folder, which is left out too).
    here = os.path.dirname(os.path.abspath(__file__))
    sys.path[:] = [graded, helpers, site] + [p for p in sys.path if os.path.abspath(p) != here]
    graded = os.path.realpath(graded)
    for name in PACKAGES:   # not the copy's code: the grader gives their import its own bound
        try:
            importlib.import_module(name)
        except Exception:
            pass
    write_frame(reply_fd, {"started": True}, [])
    for name in MODULES:   # a module that fails to import says so at each call instead
        try:
            importlib.import_module(name)
        except Exception:
            pass
    write_frame(reply_fd, {"ready": True}, [])
    while True:
        try:
            request, arrays = read_frame(request_fd)
        except EOFError:
            return 0
        try:
            reply, out = _call(request, arrays, reply_fd, request_fd, graded)
        except Exception as error:      # a value that could not be sent or received
            reply, out = {"raised": [type(error).__name__, f"(the harness) {error}"]}, []
        try:
            write_frame(reply_fd, reply, out)
        except TypeError as error:
            write_frame(reply_fd, {"raised": ["TypeError", f"(the harness) {error}"]}, [])


if __name__ == "__main__":
    raise SystemExit(main(*sys.argv[1:4]))
