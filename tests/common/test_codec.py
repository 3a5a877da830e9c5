import numpy as np
import pytest

from services.common.codec import decode_image, decode_tensor, encode_image, encode_tensor
from services.common.errors import DecodeError
from services.common.proto_gen.dexmode.v1 import tensor_pb2


@pytest.mark.parametrize("dtype", ["float32", "float16", "float64", "int32", "int64", "uint8", "bool"])
def test_tensor_round_trip_every_dtype(dtype):
    rng = np.random.default_rng(0)
    arr = (rng.normal(size=(3, 4, 5)) * 100).astype(dtype)
    out = decode_tensor(encode_tensor(arr), "x")
    assert out.dtype == arr.dtype and out.shape == arr.shape
    assert out.tobytes() == arr.tobytes()


def test_tensor_is_little_endian_on_the_wire():
    msg = encode_tensor(np.array([1.0], dtype=">f4"))
    assert msg.data == np.array([1.0], dtype="<f4").tobytes() and msg.dtype == "float32"


def test_scalar_and_empty_tensors():
    assert decode_tensor(encode_tensor(np.float32(2.5)), "s").item() == 2.5
    assert decode_tensor(encode_tensor(np.zeros((0, 64), np.float32)), "e").shape == (0, 64)


@pytest.mark.parametrize(
    "msg, field",
    [
        (tensor_pb2.Tensor(shape=[2, 3], dtype="float32", data=b"\0" * 23), "x.data"),
        (tensor_pb2.Tensor(shape=[2], dtype="complex64", data=b"\0" * 16), "x.dtype"),
        (tensor_pb2.Tensor(shape=[-1], dtype="float32", data=b""), "x.shape"),
        (tensor_pb2.Tensor(shape=[1 << 20, 1 << 10], dtype="uint8", data=b""), "x.shape"),
    ],
)
def test_malformed_tensors_name_the_field(msg, field):
    with pytest.raises(DecodeError) as info:
        decode_tensor(msg, "x")
    assert info.value.field == field and str(info.value).startswith(field)


def test_expected_shape_dtype_and_finite_checks():
    msg = encode_tensor(np.zeros(62, np.float32))
    with pytest.raises(DecodeError, match=r"state.shape: expected \[63\], got \[62\]"):
        decode_tensor(msg, "state", shape=(63,))
    with pytest.raises(DecodeError, match="state.dtype: expected float32"):
        decode_tensor(encode_tensor(np.zeros(63, np.float64)), "state", dtype="float32")
    with pytest.raises(DecodeError, match="NaN or Inf"):
        decode_tensor(encode_tensor(np.array([np.nan], np.float32)), "state", finite=True)


def test_raw_and_jpeg_image_round_trip():
    rng = np.random.default_rng(1)
    rgb = rng.integers(0, 255, size=(224, 224, 3), dtype=np.uint8)
    assert np.array_equal(decode_image(encode_image(rgb, "raw")), rgb)
    smooth = np.broadcast_to(np.linspace(0, 255, 224, dtype=np.uint8)[None, :, None], (224, 224, 3)).copy()
    back = decode_image(encode_image(smooth, "jpeg", quality=95))
    assert back.shape == smooth.shape and np.abs(back.astype(int) - smooth).mean() < 3


@pytest.mark.parametrize(
    "msg, field",
    [
        (tensor_pb2.Image(height=2, width=2, encoding=tensor_pb2.Image.RGB8, data=b"\0" * 11), "img.data"),
        (tensor_pb2.Image(height=2, width=2, encoding=tensor_pb2.Image.JPEG, data=b"not a jpeg"), "img.data"),
        (tensor_pb2.Image(height=0, width=2, encoding=tensor_pb2.Image.RGB8, data=b""), "img.height/width"),
        (tensor_pb2.Image(height=2, width=2, encoding=tensor_pb2.Image.ENCODING_UNSPECIFIED, data=b""), "img.encoding"),
    ],
)
def test_malformed_images_name_the_field(msg, field):
    with pytest.raises(DecodeError) as info:
        decode_image(msg, "img")
    assert info.value.field == field


def test_jpeg_size_must_match_header():
    msg = encode_image(np.zeros((8, 8, 3), np.uint8), "jpeg")
    msg.height = 16
    with pytest.raises(DecodeError, match="header says 16x8"):
        decode_image(msg, "img")


def test_png_is_not_accepted_as_jpeg():
    import io

    from PIL import Image

    buf = io.BytesIO()
    Image.new("RGB", (4, 4)).save(buf, format="PNG")
    msg = tensor_pb2.Image(height=4, width=4, encoding=tensor_pb2.Image.JPEG, data=buf.getvalue())
    with pytest.raises(DecodeError, match="not a JPEG"):
        decode_image(msg, "img")


def test_raw_frames_decode_as_read_only_views_and_jpeg_maps_decode_in_parallel_alike():
    from services.common.codec import decode_images, encode_images_into

    rng = np.random.default_rng(0)
    frames = {f"cam{i}": rng.integers(0, 255, (24, 32, 3), dtype=np.uint8) for i in range(3)}
    raw = {k: tensor_pb2.Image() for k in frames}
    encode_images_into(raw, frames, "raw")
    out = decode_images(raw)
    assert all(np.array_equal(out[k], frames[k]) and not out[k].flags.writeable for k in frames)
    jpeg = {k: tensor_pb2.Image() for k in frames}
    encode_images_into(jpeg, frames, "jpeg")
    parallel, serial = decode_images(jpeg), decode_images(jpeg, parallel=False)
    assert list(parallel) == list(frames)
    assert all(np.array_equal(parallel[k], serial[k]) for k in frames)
    with pytest.raises(DecodeError, match=r"images\[cam1\]"):
        encode_images_into(jpeg, {"cam0": frames["cam0"], "cam1": frames["cam1"][..., :2]}, "jpeg")


def test_a_request_built_in_place_equals_one_built_by_constructors():
    from services.common.clients.vla import make_request, synthetic_observation
    from services.common.proto_gen.dexmode.v1 import vla_pb2

    obs = synthetic_observation(3)
    req = make_request(obs, seed=7, num_steps=5, image_encoding="raw", robot_id="r1")
    ref = vla_pb2.InferRequest(observation=obs.to_proto("raw"), seed=7, has_seed=True, num_steps=5, robot_id="r1")
    assert req == ref
