"""Read a subretinal recording's OCT channels with the official MCAP reader and decode them.

Usage: python3 read_oct_images.py RUN.mcap

Prints one JSON object: per channel the message count, the images' sizes, and for every B-scan
whether the ILM drawn on it lies on the image's edge from dark vitreous to bright retina (the
mean intensity in the 6 pixels below the line over the 6 above); for every recorded volume its
dimensions and whether the decompressed data has their size. Exits non-zero on a message it
cannot decode.
"""

import base64
import io
import json
import sys

import zstandard
from mcap.reader import make_reader
from PIL import Image


def decode_png(message):
    image = Image.open(io.BytesIO(base64.b64decode(message["data"])))
    image.load()
    return image


def ilm_contrast(image, annotations):
    """Mean intensity below the ILM line over the mean above it (None without an ILM line)."""
    width, height = image.size
    pixels = image.load()
    above, below = [], []
    for line in annotations.get("points", []):
        colour = line["outline_color"]
        # The ILM is drawn green (see workflow/recording/src/oct_images.rs).
        if not (colour["g"] > 0.8 and colour["r"] < 0.5 and colour["b"] < 0.5):
            continue
        for p in line["points"]:
            x, y = int(p["x"]), int(round(p["y"]))
            if not (0 <= x < width and 6 <= y < height - 6):
                continue
            above.extend(pixels[x, y - k] for k in range(1, 7))
            below.extend(pixels[x, y + k] for k in range(1, 7))
    if not above:
        return None
    return (sum(below) / len(below)) / max(sum(above) / len(above), 1e-9)


def main(path):
    report = {"counts": {}, "bscan_sizes": [], "enface_sizes": [], "ilm_contrast": [], "unpaired_annotations": 0, "volumes": []}
    annotations = {}
    images = {}
    with open(path, "rb") as f:
        for schema, channel, message in make_reader(f).iter_messages():
            topic = channel.topic
            if not topic.startswith("/oct/"):
                continue
            report["counts"][topic] = report["counts"].get(topic, 0) + 1
            body = json.loads(message.data)
            stamp = (body["timestamp"]["sec"], body["timestamp"]["nsec"]) if "timestamp" in body else None
            if topic in ("/oct/bscan", "/oct/enface"):
                assert schema.name == "foxglove.CompressedImage", schema.name
                assert body["format"] == "png"
                image = decode_png(body)
                report["bscan_sizes" if topic == "/oct/bscan" else "enface_sizes"].append(list(image.size))
                images[(topic, message.log_time)] = image
            elif topic.endswith("/annotations"):
                assert schema.name == "foxglove.ImageAnnotations", schema.name
                annotations[(topic[: -len("/annotations")], message.log_time)] = (body, stamp)
            elif topic == "/oct/volume":
                data = zstandard.ZstdDecompressor().decompress(base64.b64decode(body["data"]))
                nx, ny, nz = body["dims"]
                report["volumes"].append({"dims": body["dims"], "complete": len(data) == nx * ny * nz, "seq": body["volume_seq"]})
    for (topic, log_time), (body, stamp) in annotations.items():
        image = images.get((topic, log_time))
        if image is None:
            report["unpaired_annotations"] += 1
            continue
        if topic == "/oct/bscan":
            contrast = ilm_contrast(image, body)
            if contrast is not None:
                report["ilm_contrast"].append(contrast)
    print(json.dumps(report))


if __name__ == "__main__":
    main(sys.argv[1])
