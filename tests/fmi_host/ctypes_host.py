"""A Python host without fmpy (any Python version): instantiates an unzipped FMU's Linux binary
with ctypes and prints, as JSON, whether it got an instance and the messages logged.

    python ctypes_host.py UNZIPDIR MODEL_IDENTIFIER FMI_MAJOR
"""
import ctypes
import json
import sys

unzipped, name, fmi = sys.argv[1], sys.argv[2], int(sys.argv[3])
messages = []
if fmi == 3:
    library = ctypes.CDLL(f"{unzipped}/binaries/x86_64-linux/{name}.so")
    Logger = ctypes.CFUNCTYPE(None, ctypes.c_void_p, ctypes.c_int, ctypes.c_char_p, ctypes.c_char_p)
    logger = Logger(lambda env, status, category, message: messages.append([status, message.decode()]))
    library.fmi3InstantiateCoSimulation.restype = ctypes.c_void_p
    instance = library.fmi3InstantiateCoSimulation(b"host", b"", f"{unzipped}/resources/".encode(), 0, 0, 0, 0,
                                                   None, ctypes.c_size_t(0), None, logger, None)
else:
    library = ctypes.CDLL(f"{unzipped}/binaries/linux64/{name}.so")
    Logger = ctypes.CFUNCTYPE(None, ctypes.c_void_p, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p, ctypes.c_char_p)

    class Callbacks(ctypes.Structure):
        _fields_ = [("logger", Logger), ("allocate", ctypes.c_void_p), ("free", ctypes.c_void_p),
                    ("step_finished", ctypes.c_void_p), ("environment", ctypes.c_void_p)]

    logger = Logger(lambda env, instance, status, category, message: messages.append([status, message.decode()]))
    callbacks = Callbacks(logger, None, None, None, None)
    library.fmi2Instantiate.restype = ctypes.c_void_p
    instance = library.fmi2Instantiate(b"host", 1, b"", f"file://{unzipped}/resources".encode(),
                                       ctypes.byref(callbacks), 0, 0)
print(json.dumps({"instance": instance is not None, "messages": messages}))
