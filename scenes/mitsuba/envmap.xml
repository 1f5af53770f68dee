<?xml version="1.0" encoding="utf-8"?>
<!-- An equirectangular environment map (sky_map.exr: a sky, a small bright sun, a dark ground
     half) lighting a textured ground, a sphere and a block under Mitsuba's path tracer, for
     Mitsuba 3 and jaxrt alike. The map is turned about the vertical and scaled. -->
<scene version="3.0.0">
    <default name="spp" value="64"/>
    <default name="width" value="160"/>
    <default name="height" value="120"/>

    <integrator type="path">
        <integer name="max_depth" value="4"/>
    </integrator>

    <sensor type="perspective">
        <float name="fov" value="40"/>
        <transform name="to_world">
            <lookat origin="0, 2.2, 4.5" target="0, 0.4, 0" up="0, 1, 0"/>
        </transform>
        <sampler type="independent">
            <integer name="sample_count" value="$spp"/>
        </sampler>
        <film type="hdrfilm">
            <integer name="width" value="$width"/>
            <integer name="height" value="$height"/>
            <rfilter type="box"/>
        </film>
    </sensor>

    <emitter type="envmap">
        <string name="filename" value="sky_map.exr"/>
        <float name="scale" value="1.5"/>
        <transform name="to_world">
            <rotate y="1" angle="30"/>
        </transform>
    </emitter>

    <shape type="rectangle">
        <transform name="to_world">
            <scale value="2.5"/>
            <rotate x="1" angle="-90"/>
        </transform>
        <bsdf type="diffuse">
            <texture type="bitmap" name="reflectance">
                <string name="filename" value="marked_checker.png"/>
            </texture>
        </bsdf>
    </shape>
    <shape type="sphere">
        <point name="center" x="-0.6" y="0.5" z="0"/>
        <float name="radius" value="0.5"/>
        <bsdf type="diffuse">
            <rgb name="reflectance" value="0.7, 0.7, 0.7"/>
        </bsdf>
    </shape>
    <shape type="cube">
        <transform name="to_world">
            <scale value="0.35"/>
            <rotate y="1" angle="30"/>
            <translate x="0.7" y="0.35" z="0.2"/>
        </transform>
        <bsdf type="twosided">
            <bsdf type="diffuse">
                <rgb name="reflectance" value="0.7, 0.3, 0.2"/>
            </bsdf>
        </bsdf>
    </shape>
</scene>
