"""Reading a user's images and videos: finding the files, choosing frames, resizing to the
model's patch grid."""

from __future__ import annotations

import glob
from pathlib import Path
from typing import Any, Callable, Iterator

import numpy as np
import torch

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".webp", ".tif", ".tiff")
VIDEO_SUFFIXES = (".mp4", ".mov", ".avi", ".mkv", ".webm", ".m4v")


def sample_frames(count: int, stride: int = 1, max_frames: int | None = None) -> list[int]:
    """Indices ``0, stride, 2*stride, ...``, at most ``max_frames`` of them (the paper takes
    333 of 1000 frames with stride 3)."""
    if stride < 1 or (max_frames is not None and max_frames < 1):
        raise ValueError(f"stride and max_frames must be positive; got {stride}, {max_frames}")
    return list(range(0, count, stride))[:max_frames]


def find_images(spec: str | Path | list[str | Path]) -> list[Path]:
    """Image files of a folder (sorted by name), of a glob pattern, or of a list of files and
    patterns (what a shell makes of an unquoted glob); a video file is returned as itself."""
    specs = list(spec) if isinstance(spec, (list, tuple)) else [spec]
    files: list[Path] = []
    for item in specs:
        path = Path(item)
        if path.is_dir():
            files += sorted(p for p in path.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
        elif path.is_file():
            files.append(path)
        else:
            files += sorted(Path(p) for p in glob.glob(str(item)) if Path(p).suffix.lower() in IMAGE_SUFFIXES)
    videos = [f for f in files if f.suffix.lower() in VIDEO_SUFFIXES]
    if videos and len(files) > 1:
        raise ValueError(f"give one video or images, not both / several videos; got {len(files)} inputs including {videos[0]}")
    if not files:
        shown = ", ".join(map(str, specs)) if len(specs) > 1 else repr(str(specs[0]))
        missing = [str(item) for item in specs if not glob.has_magic(str(item)) and not Path(item).exists()]
        why = f": {', '.join(missing)} {'does' if len(missing) == 1 else 'do'} not exist" if missing else ""
        raise FileNotFoundError(f"no images ({', '.join(IMAGE_SUFFIXES)}) or video ({', '.join(VIDEO_SUFFIXES)}) found at {shown}{why}")
    return files


def is_video(files: list[Path]) -> bool:
    return len(files) == 1 and files[0].suffix.lower() in VIDEO_SUFFIXES


def iter_video(path: str | Path, every: int = 1, max_frames: int | None = None,
               bad: Callable[[int, str], None] | None = None) -> Iterator[tuple[int, Any]]:
    """Every ``every``-th frame of a video (at most ``max_frames``) as ``(index in the video, RGB
    PIL image)``, decoded one at a time with PyAV (the ``video`` extra: FFmpeg's decoders in a
    wheel, no system FFmpeg needed), so a long video is never in memory whole.

    A chosen frame the decoder refuses raises, naming it; with ``bad`` it is reported to
    ``bad(index, why)`` instead and decoding goes on with the next frame. It keeps its place
    in the count, so every later frame keeps its index."""
    sample_frames(1, every, max_frames)  # checks every and max_frames
    try:
        import av
    except ImportError:
        raise ImportError("reading a video needs PyAV: pip install 'avggt[video]'") from None
    try:
        container = av.open(str(path))
    except (av.error.FFmpegError, ValueError) as err:
        raise ValueError(f"cannot read video {path}: {err}") from None
    index = chosen = 0
    with container:
        if not container.streams.video:
            kinds = ", ".join(sorted({stream.type for stream in container.streams})) or "none"
            raise ValueError(f"video {path} has no video stream (its streams: {kinds}); give a video file with pictures")
        for packet in _packets(container, path):
            try:
                frames = [frame.to_image() for frame in packet.decode()]
            except (av.error.FFmpegError, ValueError, IndexError) as err:
                frames = [err] if packet.size else []  # a frame that did not decode keeps its place
            for frame in frames:
                if index % every == 0:
                    chosen += 1
                    if not isinstance(frame, Exception):
                        yield index, frame
                    elif bad is None:
                        raise ValueError(f"cannot decode frame {index} of video {path}: {frame}") from None
                    else:
                        bad(index, f"cannot decode it: {frame}")
                    if max_frames is not None and chosen >= max_frames:
                        return
                index += 1
    if not index:
        raise ValueError(f"video {path} has no frames")


def _packets(container: Any, path: str | Path) -> Iterator[Any]:
    """The video stream's packets; a container that cannot be read on ends the video there, with an error."""
    import av

    try:
        yield from container.demux(video=0)
    except (av.error.FFmpegError, ValueError, IndexError) as err:
        raise ValueError(f"cannot read video {path} past this point: {err}") from None


def iter_inputs(
    spec: str | Path | list[str | Path], width: int = 518, patch: int = 14, every: int = 1, max_frames: int | None = None,
    skip: Callable[[str, str], None] | None = None,
) -> Iterator[tuple[torch.Tensor, str]]:
    """:func:`load_inputs` one frame at a time: ``([3, H, W] in [0, 1], name)``, each frame
    decoded (or read) and resized as it is asked for.

    A frame that cannot be read, or whose size is not the first frame's, raises
    :class:`BadFrame` naming it (images of several sizes are refused before the first frame
    is given); with ``skip`` it is reported to ``skip(name, why)`` instead and the next
    frame follows."""
    def reject(name: str, why: str) -> None:
        if skip is None:
            raise BadFrame(name, why)
        skip(name, why)

    files = find_images(spec)
    if is_video(files):
        video = files[0]
        pictures: Iterator[tuple[str, Any]] = (
            (_video_frame_name(video, i), image)
            for i, image in iter_video(video, every, max_frames, lambda i, why: reject(_video_frame_name(video, i), why)))
    else:
        chosen = [files[i] for i in sample_frames(len(files), every, max_frames)]
        if skip is None:
            check_one_size(chosen)  # before the first frame is given, not at the first odd one
        pictures = ((f.name, f) for f in chosen)
    size = None
    for name, picture in pictures:
        try:
            image = open_image(picture) if isinstance(picture, Path) else picture
        except ValueError as err:
            reject(name, str(err))
            continue
        if size is not None and image.size != size:
            reject(name, f"it is {image.size[0]}x{image.size[1]}, the stream's frames are {size[0]}x{size[1]}")
            continue
        size = image.size
        yield images_to_tensor([image], [name], width, patch)[0], name


class BadFrame(ValueError):
    """A frame of a stream that cannot be used; ``name`` is its input's."""

    def __init__(self, name: str, why: str) -> None:
        super().__init__(f"frame {name}: {why}")
        self.name = name


def _video_frame_name(video: Path, index: int) -> str:
    return f"{video.stem}_{index:06d}.png"


def load_inputs(
    spec: str | Path | list[str | Path], width: int = 518, patch: int = 14, every: int = 1, max_frames: int | None = None
) -> tuple[torch.Tensor, list[str], int]:
    """``[S, 3, H, W]`` images of a folder, glob, list of files or one video, taking every
    ``every``-th frame / image and at most ``max_frames``; also the frames' names (a video's
    frames are ``<video>_<index>.png``) and how many frames or images there were to choose from
    (a video's: those decoded)."""
    files = find_images(spec)
    if is_video(files):
        indexed = list(iter_video(files[0], every, max_frames))
        names = [_video_frame_name(files[0], i) for i, _ in indexed]
        return images_to_tensor([image for _, image in indexed], names, width, patch), names, len(indexed)
    chosen = [files[i] for i in sample_frames(len(files), every, max_frames)]
    return load_images(chosen, width, patch), [f.name for f in chosen], len(files)


def load_images(files: list[Path], width: int = 518, patch: int = 14) -> torch.Tensor:
    """``[S, 3, H, W]`` in [0, 1]: each image resized to ``width`` with the height scaled
    to keep its aspect and rounded to a multiple of ``patch``, then centre-cropped to at most
    ``width`` rows (the upstream demos' "crop" preprocessing). All inputs must share one size."""
    check_width(width, patch)
    return images_to_tensor([open_image(f) for f in files], [Path(f).name for f in files], width, patch)


def open_image(path: str | Path) -> Any:
    """The image file ``path`` read whole, as an RGB PIL image; a ValueError naming it if it cannot be."""
    try:
        from PIL import Image
    except ImportError:
        raise ImportError("reading images needs Pillow: pip install pillow") from None
    try:
        return Image.open(path).convert("RGB")
    except Exception as err:  # noqa: BLE001 - PIL raises many kinds
        raise ValueError(f"cannot read image {path}: {err}") from None


def check_one_size(files: list[Path]) -> None:
    """Raise, naming each file's size, unless the image ``files`` share one size (read from their headers)."""
    from PIL import Image

    sizes = {}
    for f in files:
        try:
            with Image.open(f) as im:
                sizes[Path(f).name] = im.size
        except Exception as err:  # noqa: BLE001 - PIL raises many kinds
            raise ValueError(f"cannot read image {f}: {err}") from None
    if len(set(sizes.values())) > 1:
        listing = ", ".join(f"{n} {w}x{h}" for n, (w, h) in sizes.items())
        raise ValueError(f"images must all have one size; got {len(set(sizes.values()))} sizes: {listing}. Resize them to one "
                         "size first, or give only the images of one size")


def check_width(width: int, patch: int = 14) -> None:
    if width <= 0 or width % patch:
        raise ValueError(f"width must be a positive multiple of {patch} (the model's patch size); got {width}")


def images_to_tensor(opened: list[Any], names: list[str], width: int = 518, patch: int = 14) -> torch.Tensor:
    """PIL images of one size -> ``[S, 3, H, W]`` as :func:`load_images` describes."""
    from PIL import Image

    check_width(width, patch)
    sizes = {im.size for im in opened}
    if len(sizes) > 1:
        listing = ", ".join(f"{n} {im.size[0]}x{im.size[1]}" for n, im in zip(names, opened))
        raise ValueError(f"images must all have one size; got {len(sizes)} sizes: {listing}. Resize them to one size "
                         "first (for example ImageMagick's mogrify -resize 1024x768! *.jpg), or give only the images of "
                         "one size; --width sets the width every image is scaled to, keeping each one's aspect ratio, "
                         "so it cannot make them one size")
    (w0, h0), = sizes
    height, top, rows = resize_plan(w0, h0, width, patch)
    frames = []
    for im in opened:
        arr = np.asarray(im.resize((width, height), Image.Resampling.BICUBIC), dtype=np.float32) / 255.0
        frames.append(torch.from_numpy(arr).permute(2, 0, 1))
    return torch.stack(frames).clamp(0, 1)[:, :, top : top + rows]


def resize_plan(w0: int, h0: int, width: int = 518, patch: int = 14) -> tuple[int, int, int]:
    """How :func:`load_images` maps a ``w0 x h0`` image: resized height, first kept row and
    number of kept rows (so ground truth can be mapped the same way)."""
    height = max(patch, round(h0 * width / w0 / patch) * patch)
    rows = min(height, width)
    return height, (height - rows) // 2, rows
