"""Rollout videos: animated GIFs with the active expert drawn on a banner in its colour (the colours
analysis/analyze.py's figures use)."""

import os


def expert_color(expert):
    """RGB colour of an expert id, the same as in analysis/analyze.py's figures; None (dense) = grey.

    matplotlib's tab20 holds 10 hues in dark/light pairs: experts 0-9 get the 10 dark hues, 10-19 the
    light ones, so neighbouring ids never look alike.
    """
    if expert is None or expert < 0:
        return (128, 128, 128)
    import matplotlib

    r, g, b, _ = matplotlib.colormaps["tab20"]((2 * expert) % 20 + (expert // 10) % 2)
    return int(255 * r), int(255 * g), int(255 * b)


def write_gif(frames, path, stride=2, fps=10):
    """Write [(image (H, W, 3) uint8, (expert id or None, text))] as an animated GIF with Pillow.

    Pillow is already a robosuite dependency, so videos need no extra package. The text (e.g.
    "chunk 4  E3 forced") is drawn on a banner in the expert's colour. Every `stride`-th frame is kept:
    20 Hz control / 2 = 10 fps plays in real time and halves the file.
    """
    from PIL import Image, ImageDraw

    images = []
    for image, (expert, text) in frames[::stride]:
        banner = 18
        canvas = Image.new("RGB", (image.shape[1], image.shape[0] + banner), expert_color(expert))
        canvas.paste(Image.fromarray(image), (0, banner))
        ImageDraw.Draw(canvas).text((4, 3), text, fill=(255, 255, 255))
        images.append(canvas)
    if images:
        os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
        images[0].save(path, save_all=True, append_images=images[1:], duration=int(1000 / fps), loop=0)
