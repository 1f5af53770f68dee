<?xml version="1.0" encoding="utf-8"?>
<!-- A constant sky over a sphere and a block on a ground square, for Mitsuba 3 and jaxrt alike:
     the environment lights everything it reaches (the shadows are where the ground does not see
     the whole sky), and a point light adds a hard shadow. -->
<scene version="3.0.0">
    <default name="spp" value="64"/>
    <default name="width" value="160"/>
    <default name="height" value="120"/>

    <integrator type="direct"/>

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

    <emitter type="constant">
        <rgb name="radiance" value="0.8, 0.9, 1.1"/>
    </emitter>
    <emitter type="point">
        <point name="position" x="2" y="3" z="1.5"/>
        <rgb name="intensity" value="6, 5, 4"/>
    </emitter>

    <shape type="rectangle">
        <transform name="to_world">
            <scale value="2.5"/>
            <rotate x="1" angle="-90"/>
        </transform>
        <bsdf type="diffuse">
            <rgb name="reflectance" value="0.6, 0.55, 0.5"/>
        </bsdf>
    </shape>
    <shape type="sphere">
        <point name="center" x="-0.6" y="0.5" z="0"/>
        <float name="radius" value="0.5"/>
        <bsdf type="diffuse">
            <rgb name="reflectance" value="0.2, 0.4, 0.7"/>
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
